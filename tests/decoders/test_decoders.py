"""Decoder parts: gather sampler == grid_sample, pyramid == pixel_shuffle, tiling invariance, FFN."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from uq4r.decoders.cross_attention import CrossAttentionDecoder
from uq4r.decoders.ffn import FFN
from uq4r.decoders.fusion import GatedFusion
from uq4r.decoders.pyramid import PixelShufflePyramid
from uq4r.decoders.sampling import sample_views


def _grid_sample_reference(vol, uv, view):
    """The previous implementation: views on the depth axis of a 3D grid_sample."""
    B, D, T, H, W = vol.shape
    z = (view.to(uv.dtype) + 0.5) / T * 2 - 1
    grid = torch.cat([uv, z[..., None]], dim=-1).reshape(B, 1, 1, -1, 3)
    out = F.grid_sample(vol, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(B, D, -1).transpose(1, 2)


@pytest.mark.parametrize("channels_last", [True, False])
def test_sample_views_equals_grid_sample_values_and_gradients(channels_last):
    torch.manual_seed(0)
    vol = torch.randn(2, 3, 4, 5, 7, dtype=torch.float64)
    if channels_last:
        vol = vol.contiguous(memory_format=torch.channels_last_3d)
    vol.requires_grad_(True)
    uv = (torch.rand(2, 50, 2, dtype=torch.float64) * 2.6 - 1.3).requires_grad_(True)  # some outside: border
    view = torch.randint(0, 4, (2, 50))
    got, ref = sample_views(vol, uv, view), _grid_sample_reference(vol, uv, view)
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)
    w = torch.randn_like(ref)
    g_got = torch.autograd.grad((got * w).sum(), [vol, uv])
    g_ref = torch.autograd.grad((ref * w).sum(), [vol, uv])
    for a, b in zip(g_got, g_ref):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)


def test_sample_views_low_precision_keeps_coordinates_exact():
    """bf16 features: weights come from fp32 coordinates, so only feature rounding remains."""
    torch.manual_seed(0)
    vol = torch.randn(1, 8, 2, 64, 64)
    uv = torch.rand(1, 100, 2) * 2 - 1
    view = torch.randint(0, 2, (1, 100))
    ref = _grid_sample_reference(vol, uv, view)
    got = sample_views(vol.bfloat16(), uv, view).float()
    assert (got - ref).abs().max() < 0.05  # bf16 rounding of values ~ 2^-8 relative, not pixel shifts


def test_sample_views_rejects_bad_shapes():
    vol = torch.randn(1, 4, 2, 3, 3)
    with pytest.raises(ValueError, match=r"uv \(B, Q, 2\)"):
        sample_views(vol, torch.zeros(1, 5, 3), torch.zeros(1, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="view"):
        sample_views(vol, torch.zeros(1, 5, 2), torch.zeros(1, 4, dtype=torch.long))


def test_pyramid_equals_pixel_shuffle_and_is_channels_last():
    torch.manual_seed(0)
    pyr = PixelShufflePyramid((8, 8, 8, 8), dim=4, factors=(4, 2, 1, 1))
    layers = [torch.randn(2, 3, 5, 6, 8) for _ in range(4)]
    for x, proj, f, got in zip(layers, pyr.proj, pyr.factors, pyr(layers)):
        B, T, h, w, _ = x.shape
        y = proj(x).reshape(B * T, h, w, -1).permute(0, 3, 1, 2)
        y = F.pixel_shuffle(y, f) if f > 1 else y
        torch.testing.assert_close(got, y.reshape(B, T, 4, h * f, w * f).transpose(1, 2), atol=0, rtol=0)
        assert got.is_contiguous(memory_format=torch.channels_last_3d)


@pytest.mark.parametrize("tile", [1, 7, 64])
def test_cross_attention_tiling_does_not_change_results(tile):
    """Unequal groups (one target view gets most queries) exercise the dropped-group path."""
    torch.manual_seed(0)
    dec = CrossAttentionDecoder(dim=16, num_blocks=2, num_heads=2).double()
    B, Q, T, N = 2, 40, 3, 6
    q_s = torch.randn(B, Q, 16, dtype=torch.float64)
    t = torch.zeros(B, Q, dtype=torch.long)
    t[:, ::5] = 1
    t[1, ::13] = 2
    targets = torch.randn(B, T, N, 16, dtype=torch.float64)
    ref = dec(q_s, t, targets)
    got = dec(q_s, t, targets, tile_size=tile)
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)
    # gradients flow through the tiled path exactly as through the untiled one
    q1, q2 = q_s.clone().requires_grad_(True), q_s.clone().requires_grad_(True)
    w = torch.randn_like(ref)
    g1 = torch.autograd.grad((dec(q1, t, targets) * w).sum(), q1)[0]
    g2 = torch.autograd.grad((dec(q2, t, targets, tile_size=tile) * w).sum(), q2)[0]
    torch.testing.assert_close(g1, g2, atol=1e-12, rtol=0)


@pytest.mark.parametrize("tile", [None, 7])
def test_cross_attention_in_order_groups_skip_the_scatter_and_match_it(tile, monkeypatch):
    """Each batch item's queries on one view are their own layout; the result equals the scattered path's."""
    torch.manual_seed(0)
    dec = CrossAttentionDecoder(dim=16, num_blocks=2, num_heads=2).double()
    B, Q, T, N = 2, 20, 3, 6
    q_s = torch.randn(B, Q, 16, dtype=torch.float64)
    t = torch.tensor([[1], [2]]).expand(B, Q)
    targets = torch.randn(B, T, N, 16, dtype=torch.float64)
    scatters = []
    real_zeros = torch.Tensor.new_zeros
    monkeypatch.setattr(
        torch.Tensor, "new_zeros", lambda self, *a, **k: scatters.append(a) or real_zeros(self, *a, **k)
    )
    got = dec(q_s, t, targets, tile_size=tile)
    assert scatters == []  # in order: no padded copy of the queries was made
    # one extra query on another view first breaks the order; queries never interact, so the
    # others' results must be the same
    q2 = torch.cat([torch.randn(B, 1, 16, dtype=torch.float64), q_s], 1)
    t2 = torch.cat([torch.zeros(B, 1, dtype=torch.long), t], 1)
    ref = dec(q2, t2, targets, tile_size=tile)
    assert len(scatters) == 1
    torch.testing.assert_close(got, ref[:, 1:], atol=1e-12, rtol=0)


def test_ffn_inplace_gelu_only_without_autograd():
    torch.manual_seed(0)
    ffn = FFN(8, 32, 4)
    x = torch.randn(3, 8)
    ref = ffn.fc2(F.gelu(ffn.fc1(x)))
    with torch.no_grad():
        torch.testing.assert_close(ffn(x), ref)
    x.requires_grad_(True)
    ffn(x).sum().backward()  # the training path must keep GELU's input for backward
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert set(ffn.state_dict()) == {"fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"}  # timm Mlp's keys


def test_gated_fusion_matches_paper_formula():
    """z = g * h~ + (1 - g) * f_k with g = sigmoid(W_g [h~; f_k]), computed without the concatenation."""
    torch.manual_seed(0)
    fus = GatedFusion((6, 6, 6, 6), dim=6)
    feats = [torch.randn(2, 5, 6) for _ in range(4)]
    h = feats[0]
    for k in range(1, 4):
        h_t = fus.w_h[k - 1](h)
        g = torch.sigmoid(fus.w_g[k - 1](torch.cat([h_t, feats[k]], dim=-1)))
        h = fus.ffns[k - 1](fus.norms[k - 1](g * h_t + (1 - g) * feats[k]))
    torch.testing.assert_close(fus(feats), h, atol=1e-6, rtol=0)


def test_local_correlation_refiner_sees_the_target_around_the_estimate():
    from uq4r.decoders.refine import LocalCorrelationRefiner

    torch.manual_seed(0)
    ref = LocalCorrelationRefiner(dim=8, level_dims=(4, 4), levels=(0,), radius=1)
    torch.nn.init.normal_(ref.mlp[-1].weight)  # make the update visible
    pyr = [torch.randn(1, 4, 2, 6, 6), torch.randn(1, 4, 2, 3, 3)]
    q = torch.randn(1, 3, 8)
    uv = torch.rand(1, 3, 2) * 2 - 1
    s, t = torch.zeros(1, 3, dtype=torch.long), torch.ones(1, 3, dtype=torch.long)
    a = ref(q, pyr, uv, s, t, uv)
    pyr2 = [pyr[0].clone(), pyr[1]]
    pyr2[0][:, :, 1] = torch.randn(1, 4, 6, 6)  # change the target view only
    b = ref(q, pyr2, uv, s, t, uv)
    assert a.shape == q.shape and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="levels"):
        LocalCorrelationRefiner(dim=8, level_dims=(4, 4), levels=(3,))


def test_refiner_in_the_model_needs_a_corr_head():
    import uq4r

    small = {
        "backbone.stem_dims": [8, 8, 16],
        "backbone.embed_dim": 16,
        "backbone.depth": 2,
        "backbone.num_heads": 2,
        # the refiner reads the paper's corr head from q_c (the recipe's corr head reads the matcher)
        "matcher": None,
        "camera_head.match_motion": None,  # it reads the matcher's keys
        "heads.corr": {"name": "mlp", "input": "qc", "out_channels": 2, "activation": "identity"},
    }
    model = uq4r.create_model("quickstart", **small, refiner={"name": "local_correlation"})
    enc = model.encode(torch.rand(1, 2, 3, 28, 28))
    out = model.query(
        enc, torch.rand(1, 4, 2) * 2 - 1, torch.zeros(1, 4, dtype=torch.long), torch.ones(1, 4, dtype=torch.long)
    )
    assert out.flow.shape == (1, 4, 3)
    with pytest.raises(ValueError, match="corr"):
        uq4r.create_model(
            "quickstart",
            refiner={"name": "local_correlation"},
            **{**small, "heads.corr": None, "heads.corr_conf": None},
        )


def test_pyramid_factors_must_match_the_backbone_levels():
    import uq4r

    with pytest.raises(ValueError, match=r"3 factors \(4, 2, 1\) but the backbone returns 4 feature levels"):
        PixelShufflePyramid((8, 8, 8, 8), dim=4, factors=(4, 2, 1))
    with pytest.raises(ValueError, match="pyramid.factors"):
        uq4r.create_model("uq4r_tiny", **{"pyramid.factors": [4, 2, 1, 1, 1]})


def test_model_reads_the_backbones_declared_level_count(monkeypatch):
    import uq4r
    from uq4r.backbones.tiny_vit import TinyViT

    monkeypatch.setattr(TinyViT, "num_levels", 3, raising=False)
    with pytest.raises(ValueError, match="declares 3 feature levels"):
        uq4r.create_model("uq4r_tiny")


def test_fourier_position_angles_stay_float32_under_low_precision_weights():
    from uq4r.decoders.position import FourierPosition

    torch.manual_seed(0)
    pos = FourierPosition(16, num_freqs=8)
    uv = torch.rand(2, 9, 2) * 2 - 1
    ref = pos(uv)
    low = FourierPosition(16, num_freqs=8)
    low.load_state_dict(pos.state_dict())
    low = low.to(torch.bfloat16)  # float32 uv into bf16 weights: the 2^7 pi angles are taken in float32
    out = low(uv)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, atol=0.05, rtol=0.05)
