# Ablation: "w/o multi-scale" source pyramid (q_s from the deepest level only).
_base_: uq4r_tiny
model: {fusion: {name: single_scale}}
