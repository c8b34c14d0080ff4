# UniQuery4R on VGGT-1B (aggregator layers 4/11/17/23 -> 2048-D tokens) with VGGT's camera head.
# Load VGGT weights: uq4r.io.weights.load_pretrained(model.backbone, "model.pt") and
# the same for model.camera_head (each module maps VGGT's aggregator./camera_head. prefixes).
_base_: base
name: uq4r_vggt_1b
model:
  backbone: {name: vggt_1b}
  camera_head: {name: camera, trunk_depth: 4, num_heads: 16, mlp_ratio: 4.0, init_values: 0.01}
