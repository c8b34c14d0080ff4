"""uq4r.runtime.precision: choosing bf16 / fp32, the bf16 region, and how far bf16 outputs stray from fp32."""

from __future__ import annotations

import argparse

import pytest
import torch
from torch import nn

from uq4r.config import load_config
from uq4r.factory import create_model
from uq4r.heads.mlp import mlp2
from uq4r.layers import fused
from uq4r.model import QUERY_FIELDS
from uq4r.runtime import precision as P

# Bounds on |bf16 - fp32| per output (tiny and paper-width models, docs/precision.md): measured medians
# are 2e-4 .. 2e-3 and maxima 1e-3 .. 1e-2 (bf16 keeps 8 mantissa bits: 4e-3 relative per rounding,
# a few roundings deep); the bounds leave ~5x room. The flow direction is a normalized vector, so
# queries whose raw flow is near zero can turn by a lot: only its 99th percentile is bounded.
MEDIAN_TOL = 5e-3
MAX_TOL = 5e-2
DIRECTION_KEYS = ("flow", "flow_dir")
P99_TOL = 5e-2


def test_resolve_precision_names_and_auto(monkeypatch):
    assert P.resolve_precision("fp32", "cpu") == torch.float32
    assert P.resolve_precision("BF16", "cpu") == torch.bfloat16
    monkeypatch.setattr(P, "cpu_has_fast_bf16", lambda: True)
    assert P.resolve_precision("auto", "cpu") == torch.bfloat16
    monkeypatch.setattr(P, "cpu_has_fast_bf16", lambda: False)
    assert P.resolve_precision("auto", "cpu") == torch.float32
    with pytest.raises(ValueError, match="unknown precision 'fp8'.*auto, fp32, bf16"):
        P.resolve_precision("fp8", "cpu")
    assert P.precision_name(torch.bfloat16) == "bf16"
    with pytest.raises(ValueError, match="no precision name"):
        P.precision_name(torch.float16)


def test_cpu_flags_read_from_cpuinfo(tmp_path):
    P.cpu_has_fast_bf16.cache_clear()
    f = tmp_path / "cpuinfo"
    f.write_text("processor: 0\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n")
    assert P.cpu_has_fast_bf16(str(f)) is True
    g = tmp_path / "cpuinfo_avx2"
    g.write_text("processor: 0\nflags\t\t: fpu sse avx2\n")
    assert P.cpu_has_fast_bf16(str(g)) is False
    P.cpu_has_fast_bf16.cache_clear()


def test_precision_argument():
    p = P.add_precision_argument(argparse.ArgumentParser())
    assert p.parse_args([]).precision == "auto"
    assert p.parse_args(["--precision", "fp32"]).precision == "fp32"
    with pytest.raises(SystemExit):
        p.parse_args(["--precision", "fp16"])


def test_region_runs_matmuls_in_bf16_and_restores_modules():
    model = create_model("uq4r_tiny").eval()
    a = torch.randn(8, 8)
    with P.inference_precision(torch.bfloat16, "cpu", model):
        assert (a @ a).dtype == torch.bfloat16
        with P.fp32_region("cpu"):
            assert (a @ a).dtype == torch.float32  # alignment / metrics inside a region
        assert "forward" in model.camera_head.__dict__
    assert "forward" not in model.camera_head.__dict__ and "forward" not in model.fusion.__dict__
    with P.inference_precision(torch.float32, "cpu", model):
        assert (a @ a).dtype == torch.float32
    with pytest.raises(ValueError, match="float32 and bfloat16"):
        with P.inference_precision(torch.float16, "cpu"):
            pass


def test_region_casts_the_per_query_modules_once_and_restores_their_weights():
    model = create_model("uq4r_tiny").eval()
    w = model.decoder.blocks[0].q.weight
    before, ptr = w.detach().clone(), w.data_ptr()
    T, Q = 2, 64
    x = torch.rand(1, T, 3, 56, 56)
    uv, s, t = torch.rand(1, Q, 2) * 2 - 1, torch.zeros(1, Q, dtype=torch.long), torch.ones(1, Q, dtype=torch.long)
    with torch.inference_mode(), P.inference_precision(torch.bfloat16, "cpu", model):
        assert w.dtype == torch.bfloat16 and model.fusion.parameters().__next__().dtype == torch.bfloat16
        assert model.camera_head.parameters().__next__().dtype == torch.float32  # sensitive: untouched
        enc = model.encode(x)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            out = model.query(enc, uv, s, t)
    assert w.dtype == torch.float32 and w.data_ptr() == ptr and torch.equal(w.detach(), before)
    assert out.point.dtype == torch.float32
    # the pyramid stays bf16 (sampled and fused without casts); outside the region it is refused by name
    assert enc.pyramid[0].dtype == torch.bfloat16 and enc.cameras[-1].dtype == torch.float32
    with torch.inference_mode(), pytest.raises(ValueError, match="encoded with a torch.bfloat16 pyramid"):
        model.query(enc, uv, s, t)
    if fused._FUSED_OP is not None:  # the decoder's GELU and residual adds ran in oneDNN's GEMM epilogues
        assert any("_linear_pointwise" in e.key for e in prof.key_averages())


def test_head_trunks_share_one_bf16_copy_of_their_input():
    torch.manual_seed(0)
    a, b = mlp2(16, 8, 3), mlp2(16, 8, 2)
    x, x2 = torch.randn(4, 16), torch.randn(4, 16)
    with torch.inference_mode():
        alone = []
        for m, inp in ((a, x), (b, x), (a, x2)):
            with P.bf16_trunks([m]):
                alone.append(m(inp))
        with P.bf16_trunks([a, b]):
            with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True) as prof:
                shared = [a(x), b(x)]
            shared.append(a(x2))  # another input is cast anew, not served from the memo
    casts = [
        e for e in prof.events() if e.name == "aten::_to_copy" and e.input_shapes and list(e.input_shapes[0]) == [4, 16]
    ]
    assert len(casts) == 1, f"the two heads cast their shared input {len(casts)} times"
    for got, want in zip(shared, alone):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert "forward" not in a.__dict__ and a[0].weight.dtype == torch.float32  # restored on exit


class _Toy(nn.Module):
    """A model that declares its precision groups; ``camera_head`` is named like a sensitive part but undeclared."""

    def __init__(self) -> None:
        super().__init__()
        self.cast, self.kept, self.camera_head = nn.Linear(8, 8), nn.Linear(8, 8), nn.Linear(8, 8)
        self.trunk = nn.Sequential(nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 3))
        self.head = nn.Sequential(self.trunk)  # a query head holding an MLP trunk

    def precision_groups(self) -> dict[str, list[nn.Module]]:
        return {"bf16_out": [self.cast], "fp32": [self.kept], "query_heads": [self.head]}


def test_a_declared_group_is_cast_and_undeclared_parts_are_not_guessed_by_name():
    toy = _Toy().eval()
    x = torch.randn(4, 8)
    with torch.inference_mode():
        ref_kept = toy.kept(x)
        with P.inference_precision(torch.bfloat16, "cpu", toy):
            assert toy.cast.weight.dtype == torch.bfloat16  # declared bf16_out: weights cast once
            assert toy.cast(x).dtype == torch.bfloat16
            assert toy.kept.weight.dtype == torch.float32 and torch.equal(toy.kept(x), ref_kept)  # declared fp32
            assert toy.head(x).dtype == torch.float32 and toy.trunk[0].weight.dtype == torch.bfloat16  # its trunk
            assert toy.camera_head.weight.dtype == torch.float32  # undeclared: plain autocast, whatever its name
            assert toy.camera_head(x).dtype == torch.bfloat16
    assert toy.cast.weight.dtype == torch.float32 and "forward" not in toy.kept.__dict__
    assert P.head_trunks(toy) == [toy.trunk]


def test_a_model_without_declared_groups_or_with_unknown_ones_is_refused():
    with pytest.raises(TypeError, match="Linear declares no precision_groups"):
        with P.inference_precision(torch.bfloat16, "cpu", nn.Linear(2, 2)):
            pass
    toy = _Toy()
    toy.precision_groups = lambda: {"heads": [toy.cast]}  # type: ignore[method-assign]
    with pytest.raises(ValueError, match=r"unknown group\(s\) \['heads'\]"):
        P.sensitive_modules(toy)


def test_the_model_declares_every_part_in_one_group():
    model = create_model("uq4r_tiny")
    groups = model.precision_groups()
    declared = [m for ms in groups.values() for m in ms]
    assert len(declared) == len({id(m) for m in declared})  # no part in two groups
    assert groups["bf16_out"] == [model.pyramid, model.fusion] and groups["fp32_out"] == [model.decoder]
    assert model.camera_head in groups["fp32"] and set(groups["query_heads"]) == set(model.heads.values())


def _outputs(model, precision: torch.dtype):
    torch.manual_seed(1)
    T, S, Q = 3, 56, 512
    x = torch.rand(1, T, 3, S, S)
    uv = torch.rand(1, Q, 2) * 2 - 1
    s, t = torch.randint(0, T, (1, Q)), torch.randint(0, T, (1, Q))
    with torch.inference_mode(), P.inference_precision(precision, "cpu", model):
        enc = model.encode(x)
        out = dict(model.query(enc, uv, s, t).items())
    out["cameras"] = enc.cameras[-1]
    out.update({f"dense_{k}": v for k, v in enc.dense.items()})
    return out


@pytest.mark.parametrize("overrides", [[], ["model.dim=256", "model.decoder.num_heads=8"]], ids=["tiny", "paper_width"])
def test_bf16_outputs_close_to_fp32(overrides):
    torch.manual_seed(0)
    model = create_model(load_config("uq4r_tiny", overrides)).eval()
    ref, low = _outputs(model, torch.float32), _outputs(model, torch.bfloat16)
    assert set(ref) == set(low) and set(QUERY_FIELDS) <= set(ref)
    for k, v in ref.items():
        assert low[k].dtype == torch.float32, f"{k} left the bf16 region as {low[k].dtype}"
        d = (low[k] - v).abs().flatten()
        assert torch.isfinite(d).all(), k
        assert d.median() <= MEDIAN_TOL, (k, float(d.median()))
        if k in DIRECTION_KEYS:
            assert torch.quantile(d, 0.99) <= P99_TOL, (k, float(torch.quantile(d, 0.99)))
        else:
            assert d.max() <= MAX_TOL, (k, float(d.max()))
        assert not torch.equal(low[k], v) or k == "cameras", f"{k} identical: the bf16 path did not run"


def test_narrow_backbones_stay_fp32_wide_ones_do_not():
    tiny = create_model("uq4r_tiny")
    assert tiny.backbone.embed_dim < P.BF16_MIN_BACKBONE_WIDTH
    assert any(m is tiny.backbone for m in P.sensitive_modules(tiny)["fp32"])
    wide = create_model(load_config("uq4r_tiny", ["model.backbone.embed_dim=256"]))
    assert not any(m is wide.backbone for m in P.sensitive_modules(wide)["fp32"])
    x = torch.rand(1, 2, 3, 28, 28)
    with torch.inference_mode():
        ref = tiny.encode(x)
        with P.inference_precision(torch.bfloat16, "cpu", tiny):
            low = tiny.encode(x)
    assert torch.equal(ref.camera_tokens, low.camera_tokens)  # the backbone ran in fp32
    assert not torch.equal(ref.targets, low.targets)  # the pyramid after it did not


def test_eval_metrics_of_a_checkpoint_agree_in_bf16_and_fp32(tmp_path) -> None:
    """Held-out metrics of a quickstart-architecture checkpoint: bf16 (encode/query only) within 2 % of fp32."""
    import math
    from pathlib import Path

    from uq4r.eval.cli import main as eval_main
    from uq4r.eval.protocols import evaluate, synthetic_eval_clips
    from uq4r.factory import load_model
    from uq4r.runtime.precision import PrecisionModel

    ckpt = Path(__file__).parents[1] / "fixtures" / "compat_v0_1_0.ckpt"
    model = load_model(ckpt)
    clips = synthetic_eval_clips(num_clips=2, num_views=3, height=56, width=56, num_tracks=64)
    fp32 = evaluate(model, clips, depth_stride=2)
    bf16 = evaluate(PrecisionModel(model, torch.bfloat16, "cpu"), clips, depth_stride=2)
    assert fp32.keys() == bf16.keys()
    for k, v in fp32.items():
        if math.isfinite(v):
            assert bf16[k] == pytest.approx(v, rel=0.02, abs=1e-3), k
    out = tmp_path / "ev"
    rc = eval_main(
        [
            "--checkpoint",
            str(ckpt),
            "--num-clips",
            "1",
            "--views",
            "2",
            "--size",
            "56",
            "56",
            "--num-tracks",
            "32",
            "--precision",
            "bf16",
            "--out",
            str(out),
        ]
    )
    assert rc == 0 and (out / "eval.json").is_file()
