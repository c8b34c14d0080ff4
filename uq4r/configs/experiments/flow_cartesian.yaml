# Ablation: Cartesian scene flow instead of direction-magnitude.
_base_: uq4r_tiny
model: {heads: {flow: {param: {name: cartesian}}}}
