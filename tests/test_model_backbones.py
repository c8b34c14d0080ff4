"""Every backbone family runs inside a full UniQuery4R model (tiny sizes) through encode/query."""

import pytest
import torch

import uq4r


@pytest.mark.parametrize("config", ["uq4r_tiny", "uq4r_vggt_tiny", "uq4r_da3_tiny"])
@torch.no_grad()
def test_family_in_full_model(config):
    model = uq4r.create_model(config).eval()
    images = torch.rand(1, 3, 3, 42, 56)
    enc = model.encode(images)
    out = model.query(enc, torch.rand(1, 9, 2) * 2 - 1, torch.randint(0, 3, (1, 9)), torch.randint(0, 3, (1, 9)))
    assert out.point.shape == (1, 9, 3) and torch.isfinite(out.point).all()
    assert enc.cameras[-1].shape == (1, 3, 9)
    assert model.query_dense(enc, 0, 2, stride=7).depth.shape == (1, 6, 8)


@pytest.mark.parametrize("config,backbone_params", [("uq4r_paper", 1_100_000_000), ("uq4r_vggt_1b", 900_000_000)])
def test_paper_sized_configs_build_on_meta(config, backbone_params):
    with torch.device("meta"):
        model = uq4r.create_model(config)
    n = sum(p.numel() for p in model.backbone.parameters())
    assert n > backbone_params
    assert model.pyramid.proj[0].in_features == model.backbone.layer_dims[0]


@pytest.mark.parametrize("name", uq4r.BACKBONES.list())
@torch.no_grad()
def test_every_backbone_says_how_many_levels_it_returns(name):
    """``num_levels`` / ``layer_dims`` are known at build time (the pyramid checks against them) and hold."""
    m = uq4r.BACKBONES.build(uq4r.BACKBONES.test_config(name)).eval()
    (x,) = m.example_inputs(batch_size=1)
    out = m(x)
    assert m.num_levels == len(m.layer_dims) == len(out.layers) >= 1
    assert [t.shape[-1] for t in out.layers] == list(m.layer_dims)
    assert out.camera.shape[-1] == m.camera_dim


def test_per_view_tokens_reference_view_first():
    from uq4r.backbones.base import per_view_tokens

    pair = torch.randn(2, 3, 4)
    out = per_view_tokens(pair, 4)
    assert out.shape == (4, 3, 4)
    assert torch.equal(out[0], pair[0]) and all(torch.equal(out[t], pair[1]) for t in (1, 2, 3))
    assert torch.equal(per_view_tokens(pair, 1), pair[:1])
    with pytest.raises(ValueError, match=r"\(2, \.\.\.\) pair"):
        per_view_tokens(torch.randn(3, 4), 2)
