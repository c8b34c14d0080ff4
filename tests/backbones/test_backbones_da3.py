"""DA3-style multi-view ViT: parity with the reference, published layout, contract, options."""

from __future__ import annotations

import json

import pytest
import torch

from uq4r.apps.parity import da3_config_from_reference, run_da3_fixture
from uq4r.backbones import da3
from uq4r.backbones.base import BackboneOutput
from uq4r.backbones.pretrained import PRETRAINED
from uq4r.io.state_dict import CheckpointError
from uq4r.io.weights import load_pretrained
from uq4r.registry import BACKBONES

DA3_NAMES = ["da3_vit", "da3_giant", "da3_large", "da3_base", "da3_small", "da3_tiny"]


@pytest.fixture(scope="module")
def fixture(shared_dir):
    return torch.load(shared_dir / "fixtures" / "da3" / "da3_tiny_parity.pt", weights_only=True)


@pytest.fixture(scope="module")
def manifests(shared_dir):
    d = shared_dir / "fixtures" / "da3"
    return {
        "backbone": json.loads((d / "da3_giant_backbone_manifest.json").read_text()),
        "full": json.loads((d / "da3_giant_state_dict_manifest.json").read_text()),
        "counts": json.loads((d / "da3_param_counts.json").read_text()),
    }


def _tiny_from_fixture(fixture, **kw) -> da3.DA3ViT:
    m = da3.DA3ViT(**da3_config_from_reference(fixture["config"], fixture["out_layers"]), **kw)
    m.load_state_dict(fixture["state_dict"], strict=True)
    return m.eval()


# ----------------------------------------------------------------------------- parity
@pytest.mark.parametrize("variant", ["outputs", "outputs_saddle_balanced"])
def test_parity_on_shipped_fixture(fixture, variant):
    ours = run_da3_fixture(fixture, variant)
    ref = fixture[variant]
    for k in range(4):
        assert ours[f"feats.{k}"].shape == ref["feats"][k].shape
        assert ours[f"camera_tokens.{k}"].shape == ref["camera_tokens"][k].shape
        assert (ours[f"feats.{k}"] - ref["feats"][k]).abs().max() <= 1e-4
        assert (ours[f"camera_tokens.{k}"] - ref["camera_tokens"][k]).abs().max() <= 1e-4
    if variant == "outputs":
        assert "ref_view_index" not in ours
    else:
        # The fixture was built so that the automatic choice is not view 0.
        assert torch.equal(ours["ref_view_index"], ref["ref_view_index"])
        assert ours["ref_view_index"].item() != 0


def test_variants_differ_so_the_reordering_is_exercised(fixture):
    a, b = fixture["outputs"]["camera_tokens"][3], fixture["outputs_saddle_balanced"]["camera_tokens"][3]
    assert (a - b).abs().max() > 1e-2


def test_embedding_matches_reference_debug_tokens(fixture):
    m = _tiny_from_fixture(fixture)
    x = fixture["images"]
    B, T, _, H, W = x.shape
    with torch.no_grad():
        tok = m.patch_embed(x.flatten(0, 1))
        tok = torch.cat((m.cls_token.expand(B * T, -1, -1), tok), 1) + m.interpolate_pos_embed(H // 14, W // 14)
    torch.testing.assert_close(
        tok.view(B, T, -1, m.embed_dim), fixture["debug"]["tokens_after_embed"], atol=1e-5, rtol=1e-5
    )


def test_run_fixture_rejects_unknown_variant_and_incomplete_fixture(fixture):
    with pytest.raises(KeyError, match="variant"):
        run_da3_fixture(fixture, "outputs_bogus")
    with pytest.raises(KeyError, match="state_dict"):
        run_da3_fixture({k: v for k, v in fixture.items() if k != "state_dict"})


def test_run_fixture_other_size_batch_and_shape_built_from_our_module():
    torch.manual_seed(1)
    cfg = dict(
        img_size=56,
        patch_size=14,
        embed_dim=32,
        depth=6,
        num_heads=2,
        mlp_ratio=4,
        ffn_layer="mlp",
        alt_start=2,
        qknorm_start=2,
        rope_start=2,
        rope_freq=100,
        init_values=1.0,
        cat_token=True,
    )
    out_layers = [2, 3, 4, 5]
    m = da3.DA3ViT(**da3_config_from_reference(cfg, out_layers))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    m.eval()
    images = torch.randn(2, 4, 3, 42, 84)
    with torch.no_grad():
        first = m.forward_tokens(images, "first")
        saddle = m.forward_tokens(images, "saddle_balanced")
    fx = {"config": cfg, "out_layers": out_layers, "state_dict": m.state_dict(), "images": images}
    got = run_da3_fixture(fx, "outputs")
    got_s = run_da3_fixture(fx, "outputs_saddle_balanced")
    for k in range(4):
        assert got[f"feats.{k}"].shape == (2, 4, 3 * 6, 64)
        torch.testing.assert_close(got[f"feats.{k}"], first.feats[k])
        torch.testing.assert_close(got[f"camera_tokens.{k}"], first.cameras[k])
        torch.testing.assert_close(got_s[f"feats.{k}"], saddle.feats[k])
    assert got_s["ref_view_index"].shape == (2,)


_REF_CASES = {
    # odd alt_start, qk-norm starting later than alternation, MLP FFN, concatenated tokens
    "mlp_cat": (dict(ffn_layer="mlp", alt_start=3, qknorm_start=4, rope_start=3, cat_token=True), [3, 4, 5, 6]),
    # even alt_start, an output before alternation (camera token = cls), SwiGLU, no concat
    "swiglu_nocat": (
        dict(ffn_layer="swiglufused", alt_start=2, qknorm_start=2, rope_start=3, cat_token=False),
        [1, 2, 4, 6],
    ),
}


@pytest.mark.parametrize("case", sorted(_REF_CASES))
def test_parity_against_reference_package_batch2_nonsquare(case):
    """Our module vs the installed DA3 encoder on configs/shapes the shipped fixture does not cover."""
    vt = pytest.importorskip(
        "depth_anything_3.model.dinov2.vision_transformer",
        reason="depth-anything-3 (benchmark-only extra) not installed",
    )
    from depth_anything_3.utils.logger import logger as da3_logger

    da3_logger.level = 1
    torch.manual_seed(2)
    extra, out_layers = _REF_CASES[case]
    cfg = dict(
        img_size=70,
        patch_size=14,
        embed_dim=32,
        depth=7,
        num_heads=2,
        mlp_ratio=4,
        rope_freq=100,
        init_values=1.0,
        interpolate_offset=0.1,
        interpolate_antialias=False,
        **extra,
    )
    ref = vt.DinoVisionTransformer(**cfg).eval()
    with torch.no_grad():
        for p in ref.parameters():
            p.add_(0.1 * torch.randn_like(p))
    images = torch.randn(2, 3, 3, 56, 42)
    fx = {"config": cfg, "out_layers": out_layers, "state_dict": ref.state_dict(), "images": images}
    for strategy, variant in (("first", "outputs"), ("saddle_balanced", "outputs_saddle_balanced")):
        with torch.no_grad():
            expect = ref.get_intermediate_layers(images.clone(), out_layers, ref_view_strategy=strategy)[0]
        got = run_da3_fixture(fx, variant)
        if strategy != "first":
            assert (got["ref_view_index"] != 0).any()  # the reordering path really runs
        for k, (feat, cam) in enumerate(expect):
            assert got[f"feats.{k}"].shape == feat.shape
            assert (got[f"feats.{k}"] - feat).abs().max() <= 1e-4
            assert (got[f"camera_tokens.{k}"] - cam).abs().max() <= 1e-4


# ----------------------------------------------------------------------------- published layout
def test_giant_on_meta_matches_backbone_manifest(manifests):
    m = da3.da3_giant(device="meta")
    assert next(m.parameters()).device.type == "meta"
    sd = {k: list(v.shape) for k, v in m.state_dict().items()}
    assert sd == manifests["backbone"]
    assert m.layer_dims == (3072,) * 4 and m.camera_dim == 3072
    assert m.out_layers == (19, 27, 33, 39)


def test_filter_maps_the_full_published_layout_to_ours(manifests):
    full = {k: torch.empty(v, device="meta") for k, v in manifests["full"].items()}
    mapped = da3.checkpoint_filter_fn(full)
    assert {k: list(v.shape) for k, v in mapped.items()} == manifests["backbone"]


def test_parameter_counts_every_listed_size(manifests):
    for size, entry in manifests["counts"].items():
        m = BACKBONES.build({"name": size.replace("-", "_"), "device": "meta"})
        assert sum(p.numel() for p in m.parameters()) == entry["per_top_level_params"]["backbone"], size
        for key, n in entry["backbone_breakdown"].items():
            sub = getattr(m, key.split(".")[-1], None)
            got = (
                0
                if sub is None
                else (sub.numel() if isinstance(sub, torch.nn.Parameter) else sum(p.numel() for p in sub.parameters()))
            )
            assert got == n, (size, key)


def test_giant_block_flags_and_eps(manifests):
    g = manifests["counts"]["da3-giant"]
    m = da3.da3_giant(device="meta")
    for f in g["block_flags"]:
        blk = m.blocks[f["i"]]
        assert m.is_global(f["i"]) == (f["attn"] == "global")
        assert isinstance(blk.attn.q_norm, torch.nn.LayerNorm) == f["qk_norm"]
        assert m.uses_rope(f["i"]) == f["rope"]
        assert (f["i"] in m.out_layers) == f["out"]
    assert m.blocks[0].norm1.eps == g["eps"]["block_norm1"]
    assert m.norm.eps == g["eps"]["final_norm"]
    assert m.blocks[-1].attn.q_norm.eps == g["eps"]["q_norm"]
    assert isinstance(m.blocks[0].mlp, da3.DA3SwiGLU)


def test_load_pretrained_published_and_legacy_layouts(fixture):
    sd = fixture["state_dict"]
    extra = {"model.head.projects.0.weight": torch.zeros(3), "model.cam_dec.fc_t.weight": torch.zeros(2)}
    published = {**{f"model.backbone.pretrained.{k}": v for k, v in sd.items()}, **extra}
    m = da3.da3_tiny()
    load_pretrained(m, published)
    for k, v in sd.items():
        assert torch.equal(m.state_dict()[k], v), k
    # DA3's training layout: module./.net. and the real camera token stored as camera_token_extra.
    legacy = {f"module.net.pretrained.{k}": v for k, v in sd.items() if k != "camera_token"}
    legacy["module.net.pretrained.camera_token_extra"] = sd["camera_token"]
    m2 = da3.da3_tiny()
    load_pretrained(m2, legacy)
    assert torch.equal(m2.camera_token, sd["camera_token"])
    broken = dict(published)
    broken.pop("model.backbone.pretrained.blocks.3.attn.q_norm.weight")
    m3 = da3.da3_tiny()
    before = m3.pos_embed.detach().clone()
    with pytest.raises(CheckpointError, match="q_norm"):
        load_pretrained(m3, broken)
    assert torch.equal(m3.pos_embed, before)  # all or nothing


def test_load_pretrained_from_file(tmp_path, fixture):
    from safetensors.torch import save_file

    path = tmp_path / "model.safetensors"
    save_file({f"model.backbone.pretrained.{k}": v.contiguous() for k, v in fixture["state_dict"].items()}, str(path))
    m = da3.da3_tiny(pretrained=str(path))
    assert torch.equal(m.pos_embed, fixture["state_dict"]["pos_embed"])


def test_pretrained_entries_record_licences():
    lic = {n: PRETRAINED[f"{n}.depth_anything_3"].licence for n in ("da3_small", "da3_base", "da3_large", "da3_giant")}
    assert "Apache-2.0" in lic["da3_small"] and "Apache-2.0" in lic["da3_base"]
    assert "CC-BY-NC-4.0" in lic["da3_large"] and "CC-BY-NC-4.0" in lic["da3_giant"]
    assert all("code Apache-2.0" in v for v in lic.values())


# ----------------------------------------------------------------------------- contract
def test_forward_contract_normalizes_and_reshapes(fixture):
    m = _tiny_from_fixture(fixture)
    images = torch.rand(2, 3, 3, 42, 56)
    with torch.no_grad():
        out = m(images)
        mean = torch.tensor(da3.IMAGENET_MEAN).view(1, 1, 3, 1, 1)
        std = torch.tensor(da3.IMAGENET_STD).view(1, 1, 3, 1, 1)
        tok = m.forward_tokens((images - mean) / std)
    assert isinstance(out, BackboneOutput) and len(out.layers) == 4
    for layer, feat in zip(out.layers, tok.feats):
        assert layer.shape == (2, 3, 3, 4, 96)
        torch.testing.assert_close(layer.flatten(2, 3), feat)
    assert out.camera.shape == (2, 3, 96)
    torch.testing.assert_close(out.camera, tok.cameras[-1])
    assert m.layer_dims == (96,) * 4 and m.camera_dim == 96 and m.patch_size == 14
    # Clips in a batch are independent.
    with torch.no_grad():
        single = m(images[1:])
    torch.testing.assert_close(single.layers[2], out.layers[2][1:], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("T", [1, 2, 5])
def test_any_number_of_views(T):
    m = BACKBONES.build(BACKBONES.test_config("da3_vit")).eval()
    with torch.no_grad():
        out = m(torch.rand(1, T, 3, 28, 42))
    assert all(layer.shape == (1, T, 2, 3, m.layer_dims[0]) for layer in out.layers)
    assert out.camera.shape == (1, T, m.camera_dim)


def test_bad_inputs_raise_value_error():
    m = da3.da3_tiny()
    with pytest.raises(ValueError, match="multiples of the patch size"):
        m(torch.rand(1, 2, 3, 30, 28))
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        m(torch.rand(2, 3, 28, 28))
    with pytest.raises(ValueError, match="ref_view_strategy"):
        m(torch.rand(1, 3, 3, 28, 28), ref_view_strategy="last")
    with pytest.raises(ValueError, match="out_layers"):
        da3.DA3ViT(depth=6, out_layers=(1, 2, 3, 6))


OUT_LAYERS = {1: (5,), 2: (1, 4), 4: (2, 3, 4, 5), 6: (0, 1, 2, 3, 4, 5)}


@pytest.mark.parametrize("n", sorted(OUT_LAYERS))
def test_out_layers_of_any_length(n):
    """As DINOv2's get_intermediate_layers: any increasing list; block i's output does not depend on the list."""
    cfg = {k: v for k, v in BACKBONES.test_config("da3_vit").items() if k != "out_layers"}
    torch.manual_seed(0)
    every = BACKBONES.build({**cfg, "out_layers": OUT_LAYERS[6]}).eval()
    m = BACKBONES.build({**cfg, "out_layers": list(OUT_LAYERS[n])}).eval()
    m.load_state_dict(every.state_dict())
    assert m.out_layers == OUT_LAYERS[n] and m.num_levels == n and len(m.layer_dims) == n
    (x,) = m.example_inputs()
    with torch.no_grad():
        out, ref = m(x), every(x)
    assert len(out.layers) == n
    for layer, i in zip(out.layers, m.out_layers):
        torch.testing.assert_close(layer, ref.layers[i])
    # The camera token comes from the last listed block.
    torch.testing.assert_close(out.camera, m.forward_tokens((x - m.mean) / m.std).cameras[-1])


@pytest.mark.parametrize(
    "bad,msg",
    [
        ((), "at least one"),
        ((2, 2, 3), "repeats"),
        ((3, 2), "increasing"),
        ((1, 6), r"outside \[0, 6\)"),
        ("5", "list of block indices"),
        ((1.5,), "integer"),
    ],
)
def test_bad_out_layers_name_the_problem(bad, msg):
    with pytest.raises(ValueError, match=msg):
        da3.DA3ViT(**{**da3._SMALLEST, "out_layers": bad})


def test_unknown_override_and_variant_fail_with_hints():
    with pytest.raises(TypeError, match="embed_dim"):
        da3.da3_tiny(embed_dims=32)
    with pytest.raises(KeyError, match="da3_small"):
        da3.da3_vit(variant="da3_smal")


@pytest.mark.parametrize("name", DA3_NAMES)
def test_registered_smallest_config_forward_backward(name):
    m = BACKBONES.build(BACKBONES.test_config(name))
    (x,) = m.example_inputs(batch_size=2)
    out = m(x)
    assert [tuple(t.shape[-1:]) for t in out.layers] == [(d,) for d in m.layer_dims]
    assert out.camera.shape == (2, x.shape[1], m.camera_dim)
    loss = sum(t.square().mean() for t in out.layers) + out.camera.square().mean()
    loss.backward()
    no_grad = [n for n, p in m.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not no_grad


def test_named_sizes_keep_their_family_ffn():
    assert isinstance(da3.da3_giant(**da3._SMALLEST).blocks[0].mlp, da3.DA3SwiGLU)
    assert not isinstance(da3.da3_large(**da3._SMALLEST).blocks[0].mlp, da3.DA3SwiGLU)


def test_grad_checkpointing_same_outputs_and_grads():
    torch.manual_seed(0)
    m = BACKBONES.build(BACKBONES.test_config("da3_vit"))
    (x,) = m.example_inputs()
    outs, grads = [], []
    for ckpt in (False, True):
        m.zero_grad()
        m.set_grad_checkpointing(ckpt)
        out = m(x)
        out.layers[-1].sum().backward()
        outs.append(out.layers[-1].detach())
        grads.append(m.blocks[0].attn.qkv.weight.grad.clone())
    torch.testing.assert_close(outs[0], outs[1])
    torch.testing.assert_close(grads[0], grads[1])


# ----------------------------------------------------------------------------- reference view
def test_reordering_equals_running_on_permuted_views_and_restores_order(fixture):
    m = _tiny_from_fixture(fixture)
    x = torch.randn(2, 4, 3, 28, 42)
    with torch.no_grad():
        auto = m.forward_tokens(x, "middle")
        assert auto.ref_view.tolist() == [2, 2]
        order = da3.reference_view_order(auto.ref_view, 4)
        assert order[0].tolist() == [2, 0, 1, 3]
        manual = m.forward_tokens(x[:, order[0]], "first")
    inv = order[0].argsort()
    for a, b in zip(auto.feats + auto.cameras, manual.feats + manual.cameras):
        torch.testing.assert_close(a, b[:, inv], atol=1e-5, rtol=1e-5)


def test_reordering_needs_three_views_and_default_is_view_zero(fixture):
    m = _tiny_from_fixture(fixture)
    assert m.ref_view_strategy == "first"
    x = torch.randn(1, 2, 3, 28, 28)
    with torch.no_grad():
        a, b = m.forward_tokens(x, "first"), m.forward_tokens(x, "saddle_balanced")
    assert b.ref_view.tolist() == [0]
    torch.testing.assert_close(a.feats[3], b.feats[3])


def test_select_reference_view_saddle_balanced_picks_the_middle_view():
    # cls tokens along an arc: the middle one is balanced in similarity, norm and variance.
    ang = torch.tensor([0.0, 0.5, 1.0])
    cls = torch.stack((ang.cos(), ang.sin(), torch.zeros(3)), -1) * torch.tensor([1.0, 2.0, 3.0])[:, None]
    tokens = torch.cat((cls[None, :, None], torch.zeros(1, 3, 2, 3)), dim=2)
    assert da3.select_reference_view(tokens, "saddle_balanced").tolist() == [1]
    assert da3.select_reference_view(tokens, "first").tolist() == [0]
    assert da3.select_reference_view(tokens, "saddle_sim_range").shape == (1,)


# ----------------------------------------------------------------------------- rope
def test_rope_scores_depend_only_on_relative_position():
    torch.manual_seed(0)
    hd = 16
    q, k = torch.randn(1, 1, 1, hd), torch.randn(1, 1, 1, hd)

    def score(pq, pk):
        cq, sq = da3.rope_2d_tables(torch.tensor([pq]), hd)
        ck, sk = da3.rope_2d_tables(torch.tensor([pk]), hd)
        return (da3.apply_rope_2d(q, cq, sq) * da3.apply_rope_2d(k, ck, sk)).sum()

    torch.testing.assert_close(score((3, 5), (1, 2)), score((7, 9), (5, 6)))
    assert not torch.allclose(score((3, 5), (1, 2)), score((3, 5), (2, 1)))
    cos, sin = da3.rope_2d_tables(torch.zeros(1, 2, dtype=torch.long), hd)
    torch.testing.assert_close(da3.apply_rope_2d(q, cos, sin), q)  # position (0, 0) is the identity


def test_bfloat16_autocast_and_bfloat16_weights_run_close_to_float32():
    m = da3.da3_vit(**da3._SMALLEST).eval()
    x = torch.rand(1, 3, 3, 28, 28)
    with torch.no_grad():
        ref = m(x).layers[-1]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            auto = m(x).layers[-1]
        low = da3.da3_vit(**da3._SMALLEST).eval().to(torch.bfloat16)
        low.load_state_dict(m.state_dict())
        half = low(x.to(torch.bfloat16)).layers[-1]
    scale = ref.abs().max()
    assert (auto.float() - ref).abs().max() < 0.05 * scale
    assert half.dtype == torch.bfloat16 and (half.float() - ref).abs().max() < 0.05 * scale


def test_filter_refuses_ambiguous_nested_checkpoints(fixture):
    sd = fixture["state_dict"]
    nested = {f"model.{m}.backbone.pretrained.{k}": v for m in ("da3", "da3_metric") for k, v in sd.items()}
    with pytest.raises(ValueError, match="2 DA3 encoders"):
        da3.checkpoint_filter_fn(nested)
    from uq4r.io.weights import strip_prefix

    m = load_pretrained(da3.da3_tiny(), strip_prefix(nested, "model.da3."))
    assert torch.equal(m.camera_token, sd["camera_token"])


def test_blocks_after_the_last_output_layer_are_skipped(fixture):
    full = _tiny_from_fixture(fixture)
    short = _tiny_from_fixture(fixture)
    short.out_layers = (3, 5, 6, 7)
    calls = []
    for i, blk in enumerate(short.blocks):
        blk.register_forward_hook(lambda *_, i=i: calls.append(i))
    x = torch.randn(1, 3, 3, 28, 28)
    with torch.no_grad():
        a, b = full.forward_tokens(x), short.forward_tokens(x)
    assert max(calls) == 7
    torch.testing.assert_close(b.feats[1], a.feats[0])  # block 5 output either way
