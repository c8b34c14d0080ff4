"""VGGT-style aggregator: backbone contract, VGGT semantics, VGGT-1B layout on the meta device."""

from __future__ import annotations

import json

import pytest
import torch

from uq4r.backbones.base import BackboneOutput
from uq4r.backbones.vggt import VGGT_CAMERA_HEAD_CFGS, RotaryEmbedding2D, VGGTAggregator, checkpoint_filter_fn
from uq4r.registry import BACKBONES, HEADS

TINY = dict(img_size=28, patch_size=14, embed_dim=32, depth=3, num_heads=2, patch_embed="conv", out_layers=(0, 1, 2, 2))


def perturbed(model: torch.nn.Module, scale: float = 0.1) -> torch.nn.Module:
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn_like(p))
    return model.eval()


def test_forward_contract_shapes():
    m = perturbed(VGGTAggregator(**TINY))
    images = torch.rand(2, 3, 3, 28, 42)
    out = m(images)
    assert isinstance(out, BackboneOutput)
    assert [tuple(t.shape) for t in out.layers] == [(2, 3, 2, 3, 64)] * 4
    assert out.camera.shape == (2, 3, 64)
    assert m.layer_dims == (64,) * 4 and m.camera_dim == 64 and m.patch_size == 14
    # Same as the reference-style output: patch tokens of the chosen steps, token 0 of the last.
    tokens, psi = m.forward_reference(images)
    assert psi == 5 and len(tokens) == 3
    torch.testing.assert_close(out.layers[1], tokens[1][:, :, psi:].reshape(2, 3, 2, 3, 64))
    torch.testing.assert_close(out.camera, tokens[-1][:, :, 0])
    # Output = concat(frame, global): the frame half of step 0 ignores the other views.
    single = m.forward_reference(images[:, :1])[0][0]
    torch.testing.assert_close(tokens[0][:, :1, :, :32], single[..., :32])
    assert not torch.allclose(tokens[0][:, :1, :, 32:], single[..., 32:])


def test_single_view_and_input_errors():
    m = VGGTAggregator(**TINY).eval()
    (x,) = m.example_inputs(batch_size=1)
    assert m(x[:, :1]).camera.shape == (1, 1, 64)
    with pytest.raises(ValueError, match="multiples of the patch size"):
        m(torch.rand(1, 2, 3, 28, 30))
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        m(torch.rand(2, 3, 28, 28))
    with pytest.raises(ValueError, match="out_layers"):
        VGGTAggregator(**{**TINY, "out_layers": (0, 1, 2, 3)})
    with pytest.raises(ValueError, match="patch_embed"):
        VGGTAggregator(**{**TINY, "patch_embed": "resnet"})


VGGT_OUT_LAYERS = {1: (5,), 2: (1, 4), 4: (2, 3, 4, 5), 6: (0, 1, 2, 3, 4, 5)}


@pytest.mark.parametrize("n", sorted(VGGT_OUT_LAYERS))
def test_out_layers_of_any_length(n):
    m = perturbed(VGGTAggregator(**{**TINY, "depth": 6, "out_layers": list(VGGT_OUT_LAYERS[n])}))
    assert m.out_layers == VGGT_OUT_LAYERS[n] and m.num_levels == n and m.layer_dims == (64,) * n
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        out = m(images)
        tokens, psi = m.forward_reference(images)
    assert len(out.layers) == n
    for layer, i in zip(out.layers, m.out_layers):
        torch.testing.assert_close(layer, tokens[i][:, :, psi:].reshape(1, 2, 2, 3, 64))
    torch.testing.assert_close(out.camera, tokens[-1][:, :, 0])


def test_out_layers_errors_and_repeats():
    for bad, msg in (((), "at least one"), ((0, 3), r"outside \[0, 3\)"), ((-1,), "outside"), ("0", "list")):
        with pytest.raises(ValueError, match=msg):
            VGGTAggregator(**{**TINY, "out_layers": bad})
    # Repeated steps stay valid (configs written before any-length lists pad shallow models that way).
    m = VGGTAggregator(**{**TINY, "out_layers": (2, 0, 2)}).eval()
    with torch.no_grad():
        out = m(torch.rand(1, 2, 3, 28, 28))
    assert m.num_levels == 3 and torch.equal(out.layers[0], out.layers[2])


def test_first_frame_tokens_and_view_permutation():
    """Frame 0 has its own special tokens; the other views are treated symmetrically."""
    m = perturbed(VGGTAggregator(**TINY))
    images = torch.rand(1, 3, 3, 28, 28)
    with torch.no_grad():
        out = m(images)
        swapped = m(images[:, [0, 2, 1]])
        same = m(images[:, [0, 0, 0]])
    torch.testing.assert_close(swapped.camera, out.camera[:, [0, 2, 1]])
    for a, b in zip(swapped.layers, out.layers):
        torch.testing.assert_close(a, b[:, [0, 2, 1]])
    # Identical images: views 1 and 2 agree with each other but not with the reference view.
    torch.testing.assert_close(same.camera[:, 1], same.camera[:, 2])
    assert not torch.allclose(same.camera[:, 0], same.camera[:, 1])


def test_rope_is_relative_and_identity_at_origin():
    rope = RotaryEmbedding2D(100.0)
    pos = torch.tensor([[0, 0], [2, 5], [3, 7], [7, 1], [8, 3]])
    tab = rope.tables(pos, 8, torch.float32)
    q = torch.randn(1, 1, 1, 8).expand(1, 1, 5, 8)
    k = torch.randn(1, 1, 1, 8).expand(1, 1, 5, 8)
    rq, rk = RotaryEmbedding2D.apply(q, tab), RotaryEmbedding2D.apply(k, tab)
    torch.testing.assert_close(rq[..., 0, :], q[..., 0, :])  # special tokens sit at (0, 0)
    dots = (rq[0, 0, :, None] * rk[0, 0, None, :]).sum(-1)
    # (2,5)-(3,7) and (7,1)-(8,3) have the same offset (1, 2): same score.
    torch.testing.assert_close(dots[1, 2], dots[3, 4])
    with pytest.raises(ValueError, match="divisible by 4"):
        rope.tables(pos, 6, torch.float32)


def test_grad_checkpointing_same_outputs_and_grads():
    m = perturbed(VGGTAggregator(**TINY)).train()
    x = torch.rand(1, 2, 3, 28, 28)

    def run():
        m.zero_grad()
        out = m(x)
        loss = sum(t.square().mean() for t in out.layers) + out.camera.square().mean()
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in m.named_parameters()}

    l0, g0 = run()
    m.set_grad_checkpointing(True)
    l1, g1 = run()
    torch.testing.assert_close(l0, l1)
    assert g0.keys() == g1.keys()
    for n in g0:
        torch.testing.assert_close(g0[n], g1[n], msg=n)
    # Every parameter receives a gradient (frame 0's and the others' special tokens included).
    assert all(g.abs().sum() > 0 for n, g in g0.items()), [n for n, g in g0.items() if g.abs().sum() == 0]


def test_dinov2_patch_embed_non_square_interpolation():
    m = BACKBONES.build(BACKBONES.test_config("vggt_1b")).eval()
    assert type(m.patch_embed).__name__ == "DinoV2Embed"
    out = m(torch.rand(1, 2, 3, 28, 56))  # pos_embed grid 2x2 -> resized to 2x4
    assert out.layers[0].shape == (1, 2, 2, 4, 64)
    assert torch.isfinite(out.camera).all()


def test_registered_configs_build_and_run():
    for name in ("vggt", "vggt_tiny", "vggt_1b"):
        m = BACKBONES.build(BACKBONES.test_config(name)).eval()
        (x,) = m.example_inputs(batch_size=2)
        out = m(x)
        assert len(out.layers) == 4 and out.camera.shape == (2, x.shape[1], m.camera_dim)


def test_vggt_1b_meta_matches_manifest(shared_dir):
    fx = shared_dir / "fixtures" / "vggt"
    manifest = json.loads((fx / "vggt_1b_aggregator_camera_manifest.json").read_text())
    counts = json.loads((fx / "vggt_1b_param_counts.json").read_text())
    agg = BACKBONES.build({"name": "vggt_1b", "device": "meta"})
    with torch.device("meta"):
        head = HEADS.build(VGGT_CAMERA_HEAD_CFGS["vggt_1b"], dim_in=agg.camera_dim)
    assert agg.camera_token.is_meta
    assert agg.out_layers == (4, 11, 17, 23) and agg.layer_dims == (2048,) * 4 and agg.camera_dim == 2048
    # Documented mapping: VGGT "aggregator.<k>" -> backbone "<k>", "camera_head.<k>" -> head "<k>".
    ours = {f"aggregator.{k}": list(v.shape) for k, v in agg.state_dict().items()}
    ours.update({f"camera_head.{k}": list(v.shape) for k, v in head.state_dict().items()})
    assert sorted(set(ours) ^ set(manifest)) == []
    assert ours == manifest
    n_agg = sum(p.numel() for p in agg.parameters())
    assert n_agg == counts["params_per_top_level_module"]["aggregator"]
    assert sum(p.numel() for p in head.parameters()) == counts["params_per_top_level_module"]["camera_head"]
    for child, n in counts["params_per_aggregator_child"].items():
        obj = getattr(agg, child)
        got = obj.numel() if isinstance(obj, torch.Tensor) else sum(p.numel() for p in obj.parameters())
        assert got == n, child
    # The full VGGT state dict (with point/depth/track heads) filters down to the aggregator.
    full = json.loads((fx / "vggt_1b_state_dict_manifest.json").read_text())
    filtered = checkpoint_filter_fn({k: torch.empty(0) for k in full})
    assert set(filtered) == set(agg.state_dict())
