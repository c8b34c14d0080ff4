"""hybrid_vit: multi-resolution levels, sizes that round up, and a full model built on it."""

from __future__ import annotations

import pytest
import torch

import uq4r
from uq4r.backbones.hybrid import HybridViT


def test_levels_are_strides_2_4_8_8_finest_first():
    b = HybridViT(stem_dims=(8, 8, 16), embed_dim=16, depth=2, num_heads=2, out_dim=12)
    out = b(torch.rand(2, 3, 3, 56, 84))
    assert [tuple(x.shape) for x in out.layers] == [
        (2, 3, 28, 42, 12),
        (2, 3, 14, 21, 12),
        (2, 3, 7, 11, 12),
        (2, 3, 7, 11, 12),
    ]
    assert out.camera.shape == (2, 3, 16)


def test_views_exchange_information_through_global_blocks():
    torch.manual_seed(0)
    b = HybridViT(stem_dims=(8, 8, 16), embed_dim=16, depth=2, num_heads=2, out_dim=12).eval()
    x = torch.rand(1, 2, 3, 28, 28)
    y = x.clone()
    y[:, 1] = torch.rand(3, 28, 28)  # change view 1 only
    a, c = b(x).layers[-1][:, 0], b(y).layers[-1][:, 0]
    assert not torch.allclose(a, c)  # view 0's deep features see view 1


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="stem_dims"):
        HybridViT(stem_dims=(8, 8))
    with pytest.raises(ValueError, match="mid_layer"):
        HybridViT(depth=2, mid_layer=5)
    with pytest.raises(ValueError, match="multiples of the patch size"):
        HybridViT(stem_dims=(8, 8, 16), embed_dim=16, depth=2, num_heads=2)(torch.rand(1, 1, 3, 30, 28))


def test_quickstart_model_uses_it_and_decodes_any_level():
    cfg = {"backbone.stem_dims": [8, 8, 16], "backbone.embed_dim": 16, "backbone.depth": 2, "backbone.num_heads": 2}
    for level in (-1, 1):
        model = uq4r.create_model("quickstart", **cfg, target_level=level).eval()
        enc = model.encode(torch.rand(1, 2, 3, 28, 28))
        n = 7 * 7 if level == 1 else 4 * 4  # stride 4 / stride 8 tokens of a 28 px view
        assert enc.targets.shape[:3] == (1, 2, n)
        out = model.query(
            enc, torch.rand(1, 5, 2) * 2 - 1, torch.zeros(1, 5, dtype=torch.long), torch.ones(1, 5, dtype=torch.long)
        )
        assert out.flow.shape == (1, 5, 3) and torch.isfinite(out.depth).all()
    with pytest.raises(ValueError, match="target_level"):
        uq4r.create_model("quickstart", **cfg, target_level=4)


def test_channels_last_is_a_layout_not_a_different_model():
    torch.manual_seed(0)
    b = HybridViT(stem_dims=(8, 8, 16), embed_dim=16, depth=2, num_heads=2, out_dim=12).eval()
    x = torch.rand(1, 2, 3, 28, 42)
    nhwc = b(x).layers
    b.channels_last = False
    nchw = b(x).layers
    for a, c in zip(nhwc, nchw, strict=True):
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-5)
