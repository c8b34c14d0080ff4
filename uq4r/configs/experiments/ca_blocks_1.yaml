# Ablation: 1 cross-attention block(s) instead of 4.
_base_: uq4r_tiny
model: {decoder: {num_blocks: 1}}
