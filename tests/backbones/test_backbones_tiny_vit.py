"""tiny_vit: any number of output blocks, in block order, each block's output independent of the list."""

from __future__ import annotations

import pytest
import torch

from uq4r.backbones.tiny_vit import TinyViT

OUT_LAYERS = {1: (3,), 2: (0, 2), 4: (0, 1, 2, 3), 6: (0, 1, 2, 3, 4, 5)}


@pytest.mark.parametrize("n", sorted(OUT_LAYERS))
def test_out_layers_of_any_length(n):
    torch.manual_seed(0)
    every = TinyViT(embed_dim=32, depth=6, num_heads=2, out_layers=OUT_LAYERS[6]).eval()
    m = TinyViT(embed_dim=32, depth=6, num_heads=2, out_layers=OUT_LAYERS[n]).eval()
    m.load_state_dict(every.state_dict())
    assert m.num_levels == n and m.layer_dims == (32,) * n
    (x,) = m.example_inputs()
    with torch.no_grad():
        out, ref = m(x), every(x)
    assert len(out.layers) == n
    for layer, i in zip(out.layers, m.out_layers):
        torch.testing.assert_close(layer, ref.layers[i])


def test_bad_out_layers():
    # A repeated block used to yield fewer levels than listed; now it is refused.
    for bad, msg in (((0, 1, 1, 1), "repeats"), ((2, 1), "increasing"), ((), "at least one"), ((8,), "outside")):
        with pytest.raises(ValueError, match=msg):
            TinyViT(embed_dim=32, depth=4, num_heads=2, out_layers=bad)
