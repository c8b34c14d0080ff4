# `uq4r quickstart`: the tiny model with the loss balance that learns at CPU scale.
# At the paper's weights (displacement 50 vs direction 1) a tiny model collapses its flow
# to ~0 (magnitudes shrink, cosine stays ~0.1); a larger direction weight and half of the
# queries on moving pixels make it learn real motion. Paper-scale runs keep base.yaml's weights.
_base_: uq4r_tiny
name: quickstart
loss:
  terms:
    flow_direction: {weight: 10.0}
