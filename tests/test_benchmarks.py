"""Smoke runs of the benchmark scripts (``--smoke``) and checks of their shared helpers.

Benchmarks measure; these tests only prove the scripts run end to end, write the JSON
keys other runs are compared on, and that the helpers compute what they claim.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def keep_threads():
    """The scripts' --threads changes a process-wide setting; restore it for the other tests."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


# -- helpers --------------------------------------------------------------------------------
def test_linear_fit_and_cv():
    C = _load("_common")
    fit = C.linear_fit([1, 2, 3, 4], [3, 5, 7, 9])
    assert fit["slope"] == pytest.approx(2) and fit["intercept"] == pytest.approx(1) and fit["r2"] == pytest.approx(1)
    noisy = C.linear_fit([1, 2, 3, 4], [1, 3, 2, 4])
    assert 0 < noisy["r2"] < 1
    assert C.coefficient_of_variation([2.0, 2.0, 2.0]) == 0
    assert C.coefficient_of_variation([1.0, 3.0]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="distinct"):
        C.linear_fit([1, 1], [1, 2])
    with pytest.raises(ValueError, match="paired"):
        C.linear_fit([1], [1])


def test_peak_memory_sees_a_known_allocation():
    C = _load("_common")
    n = 4 * 2**20  # 16 MiB of float32, freed before fn returns

    def fn():
        a = torch.ones(n)
        b = a * 2  # two such buffers are live together
        return float(b[0])

    res, mem = C.peak_memory(fn, torch.device("cpu"))
    assert res == 2.0
    assert 2 * 4 * n <= mem["peak_bytes"] < 3 * 4 * n
    _, small = C.peak_memory(lambda: torch.ones(16).sum(), torch.device("cpu"))
    assert small["peak_bytes"] < 4096


def test_markdown_and_dtype_checks(tmp_path):
    C = _load("_common")
    md = C.markdown_table(["a", "b"], [[1, 0.5], [2, 12345.678]])
    assert md.splitlines()[0] == "| a | b |" and len(md.splitlines()) == 4
    with pytest.raises(ValueError, match="cells"):
        C.markdown_table(["a", "b"], [[1]])
    with pytest.raises(KeyError, match="bf16"):
        C.resolve_dtype("fp8")
    C.write_json(tmp_path / "x" / "r.json", {"k": 1})
    assert json.loads((tmp_path / "x" / "r.json").read_text()) == {"k": 1}


def test_random_queries_split_pairs_evenly():
    C = _load("_common")
    pairs = torch.tensor([[0, 1], [1, 0], [2, 1]])
    uv, s, t = C.random_queries(9, 3, torch.device("cpu"), pairs=pairs)
    assert uv.shape == (1, 9, 2) and uv.abs().max() < 1
    assert torch.equal(torch.stack([s[0], t[0]], 1), pairs.repeat_interleave(3, 0))


def test_ordered_pairs():
    R = _load("reuse")
    p = R.ordered_pairs(4)
    assert p.shape == (12, 2)
    assert (p[:, 0] != p[:, 1]).all()
    assert len({tuple(x) for x in p.tolist()}) == 12
    with pytest.raises(ValueError):
        R.ordered_pairs(1)


# -- smoke runs -------------------------------------------------------------------------------
def test_runtime_smoke(tmp_path, keep_threads, capsys):
    R = _load("runtime")
    path = tmp_path / "runtime.json"
    assert R.main(["--smoke", "--threads", "1", "--json", str(path), "--markdown", str(tmp_path / "r.md")]) == 0
    res = json.loads(path.read_text())
    for key in ("decode_ms_per_1k", "decode_r2", "encode_cv_across_q", "chunk_peak_ratio", "chunk_max_abs_diff"):
        assert isinstance(res[key], float) and math.isfinite(res[key]), key
    # chunking must not change the outputs, and must bound memory far below the unchunked run
    assert res["chunk_max_abs_diff"] < 1e-5
    mem = res["memory"]
    assert mem["Q"] == 3 * mem["chunk_size"]
    assert res["chunk_peak_ratio"] < 1.25 < res["unchunked_peak_ratio"]
    modes = [r["mode"] for r in res["query_sweep"]]
    assert modes.count("S") == len(res["settings"]["q_list"]) and "D-28^2" in modes
    assert all(r["decode_n"] == res["settings"]["repeats"] for r in res["query_sweep"])
    assert res["machine"]["torch"] == torch.__version__ and res["machine"]["logical_cores"] >= 1
    # both precisions timed in the same run, and bf16 outputs stay near fp32 (tests/runtime/test_precision.py bounds them)
    assert [r["precision"] for r in res["precision_sweep"]] == ["fp32", "bf16"]
    assert res["bf16_speedup_decode"] > 0 and res["bf16_speedup_encode"] > 0
    assert (
        res["precision_sweep"][0]["max_abs_diff_vs_first"] == 0
        and res["precision_sweep"][1]["max_abs_diff_vs_first"] < 0.5
    )
    out = capsys.readouterr().out
    assert "Encode vs clip length" in out and "| one chunk |" in out and "Precisions" in out
    assert (tmp_path / "r.md").read_text().strip() == out.strip()


def test_reuse_smoke(tmp_path, keep_threads):
    R = _load("reuse")
    path = tmp_path / "reuse.json"
    assert R.main(["--smoke", "--threads", "1", "--json", str(path)]) == 0
    res = json.loads(path.read_text())
    n = res["settings"]["views"]
    assert res["num_pairs"] == n * (n - 1) and res["queries_total"] == n * (n - 1) * res["settings"]["queries_per_pair"]
    assert res["encode_speedup"] > 0 and res["end_to_end_speedup"] > 0
    once, pair = res["median_ms"]["once"], res["median_ms"]["pairwise"]
    assert res["encode_speedup"] == pytest.approx(pair["encode"] / once["encode"])
    assert once["total"] == pytest.approx(once["encode"] + once["decode"])
    assert res["precisions"] == ["fp32", "bf16"] and res["per_precision"]["fp32"]["median_ms"] == res["median_ms"]
    assert res["per_precision"]["bf16"]["encode_speedup"] > 0 and res["bf16_speedup_once_total"] > 0


def test_limit_smoke(tmp_path, keep_threads):
    L = _load("limit")
    path = tmp_path / "limit.json"
    assert L.main(["--smoke", "--threads", "1", "--json", str(path)]) == 0
    res = json.loads(path.read_text())
    assert res["matmul_gflops"] > 0
    qs = [str(q) for q in res["settings"]["q_list"]]
    assert set(res["decoder_flops_ratio"]) == set(qs) == set(res["decoder_gflops"])
    for q in qs:
        assert 0 < res["decoder_flops_ratio"][q] < 5
    # FLOPs are counted, not timed: per-query FLOPs barely move with Q (only the K/V projection is shared)
    fpq = [r["flops_per_query"] for r in res["rows"]]
    assert max(fpq) / min(fpq) < 1.1
    assert res["rows"][0]["flop_share_per_op"]  # per-op split is reported
    assert res["profile_top"] and res["profile_top"][0]["self_ms"] > 0
    # the machine's limit is the best matmul over fp32 and bf16; the decoder in its fastest precision against it
    assert res["best_matmul_dtype"] in ("fp32", "bf16")
    per = res["matmul_gflops_per_dtype"]
    assert res["best_matmul_gflops"] >= max(max(v.values()) for v in per.values())
    assert set(res["decoder_flops_ratio_best"]) == set(qs) and set(res["decoder_gflops_per_precision"]) == {
        "fp32",
        "bf16",
    }
    for q in qs:
        p = res["decoder_fastest_precision"][q]
        assert res["decoder_gflops_per_precision"][p][q] == max(
            v[q] for v in res["decoder_gflops_per_precision"].values()
        )
        assert 0 < res["decoder_flops_ratio_best"][q] < 5


def test_flop_count_matches_hand_count_for_a_linear():
    L = _load("limit")
    lin = torch.nn.Linear(32, 16)
    x = torch.randn(10, 32)
    total, per_op = L.count_flops(lambda: lin(x))
    assert total == 2 * 10 * 32 * 16
    assert sum(per_op.values()) == total


def test_flop_count_includes_attention():
    L = _load("limit")
    q, k, v = torch.randn(2, 4, 100, 16), torch.randn(2, 4, 50, 16), torch.randn(2, 4, 50, 16)
    with torch.inference_mode():
        total, _ = L.count_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v))
    assert total == 2 * (2 * 2 * 4 * 100 * 50 * 16)  # QK^T and AV


def test_attention_smoke(tmp_path, keep_threads):
    A = _load("attention")
    path = tmp_path / "attention.json"
    assert A.main(["--smoke", "--threads", "1", "--json", str(path)]) == 0
    res = json.loads(path.read_text())
    assert {r["role"] for r in res["rows"]} == {"decoder", "backbone"}
    for r in res["rows"]:
        assert set(r["ms"]) == set(A.PATHS) and r["fastest"] == min(r["ms"], key=r["ms"].get)
        assert r["max_abs_diff"]["sdpa_fp32"] == 0
        assert max(r["max_abs_diff"].values()) < 0.05  # every bf16 path computes the same attention


def test_backbones_without_reference_times_ours(tmp_path, keep_threads, monkeypatch):
    B = _load("backbones")
    monkeypatch.setattr(B, "_reference_small", lambda: (None, "not installed (test)"))
    path = tmp_path / "bb.json"
    assert B.main(["--quick", "--threads", "1", "--reps", "1", "--json", str(path)]) == 0
    res = json.loads(path.read_text())
    assert res["ratio_bf16_vs_reference_fp32"] is None and "not installed" in res["reference_missing"]
    assert set(res["median_s"]) == {"ours_fp32", "ours_bf16"} and res["bf16_speedup"] > 0
    assert res["max_abs_diff_vs_fp32"]["fp32"] == 0 and 0 < res["max_abs_diff_vs_fp32"]["bf16"] < 1


@pytest.mark.slow
def test_train_throughput_smoke(tmp_path, keep_threads):
    from test_lit_train import TINY_QUICKSTART

    T = _load("train")
    path = tmp_path / "train.json"
    argv = ["--quick", "--threads", "1", "--json", str(path)]
    for o in TINY_QUICKSTART:
        argv += ["--override", o]
    assert T.main(argv) == 0
    res = json.loads(path.read_text())
    assert res["steps_per_s"] > 0 and 0 < res["data_share"] < 1
    assert res["step_ms"]["n"] == 5
    assert res["clip"]["height"] == 56
    # both training precisions ran the same steps; today's top-level keys are the fp32 run's
    assert set(res["precisions"]) == {"fp32", "bf16-mixed"} and res["bf16_speedup_train"] > 0
    assert res["steps_per_s"] == res["precisions"]["fp32"]["steps_per_s"]


@pytest.mark.slow
def test_data_memory_smoke(tmp_path, keep_threads):
    D = _load("data_memory")
    path = tmp_path / "mem.json"
    assert D.main(["--smoke", "--json", str(path), "--markdown", str(tmp_path / "mem.md")]) == 0
    res = json.loads(path.read_text())
    assert res["frames"] == 20 and res["tracks"] == 1000
    after = res["runs"]["after"]
    assert after["build"]["peak_rss_above_start_mb"] >= 0 and "sample" in after


@pytest.mark.slow
def test_predict_video_smoke(tmp_path, keep_threads):
    V = _load("predict_video")
    path = tmp_path / "pv.json"
    assert V.main(["--smoke", "--json", str(path), "--markdown", str(tmp_path / "pv.md")]) == 0
    res = json.loads(path.read_text())
    cases = {c["case"]: c for c in res["cases"]}
    assert set(cases) == {"after", "after_intrinsics"}
    assert all(c["returncode"] == 0 and c["intrinsics_finite"] for c in cases.values())
    assert cases["after_intrinsics"]["intrinsics_max_abs_diff_to_given"] < 1e-3


def test_camera_kinds_rotation_error_of_a_known_offset() -> None:
    """A prediction whose view 1 is off by a 10 deg yaw scores 10 deg on pair (0, 1), 0 on the rest; bad shapes fail."""
    ck = _load("camera_kinds")
    a = math.radians(10.0)
    yaw = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    true = torch.eye(4).repeat(3, 1, 1)
    pred = true.clone()
    pred[1, :3, :3] = yaw
    # pairs (0,1) and (1,2) are each 10 deg off, (0,2) exact: mean 20/3
    assert math.isclose(ck.pair_rotation_error(pred, true), 20.0 / 3.0, abs_tol=1e-4)  # float32 input
    assert ck.pair_rotation_error(true, true) == 0.0
    with pytest.raises(ValueError, match="poses must both be"):
        ck.pair_rotation_error(pred[:, :3], true)


def test_camera_kinds_more_clips_per_kind_keep_the_default_clips(monkeypatch: pytest.MonkeyPatch) -> None:
    """--clips-per-kind N: N orbits, dollies and pans and N / 2 static clips, each kind from its own seeds, so the
    default 14 clips are the first of any larger set; fewer than 2 per kind is refused."""
    ck = _load("camera_kinds")
    calls: list[dict] = []

    def fake(**kw):
        calls.append(kw)
        return [{"seed": kw["seed"] + i, "camera_motion": kw["camera_motion"]} for i in range(kw["num_clips"])]

    monkeypatch.setattr(ck, "synthetic_eval_clips", fake)
    default, larger = ck.balanced_clips(), ck.balanced_clips(8)
    assert [c["camera_motion"] for c in default].count("static") == 2 and len(default) == 14
    assert [c["camera_motion"] for c in larger].count("static") == 4 and len(larger) == 28
    for kind in ck.KINDS:
        a = [c["seed"] for c in default if c["camera_motion"] == kind]
        b = [c["seed"] for c in larger if c["camera_motion"] == kind]
        assert b[: len(a)] == a
    with pytest.raises(ValueError, match="per_kind must be >= 2"):
        ck.balanced_clips(1)


def test_camera_field_solve_recovers_a_known_small_motion() -> None:
    """camera_field: the exact field of a known camera motion, solved with the true depth, gives the motion back."""
    cf = _load("camera_field")
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    g = torch.Generator().manual_seed(0)
    H = W = 56
    depth = 2.0 + 3.0 * torch.rand(1, H, W, generator=g)  # a rough scene: parallax separates w from t
    K = torch.tensor([[50.0, 0.0, 27.5], [0.0, 50.0, 27.5], [0.0, 0.0, 1.0]])
    w_true = torch.tensor([0.004, -0.02, 0.003], dtype=torch.float64)
    t_true = torch.tensor([0.03, -0.005, 0.02], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    E[1, :3, :3] = axis_angle_to_rotation_matrix(w_true[None])[0]
    E[1, :3, 3] = t_true
    clip = {
        "images": torch.zeros(2, 3, H, W),
        "depth": depth.expand(2, H, W),
        "intrinsics": K.expand(2, 3, 3),
        "extrinsics": E,
    }
    disp, d = cf.exact_field(clip, 14, 14)
    assert disp.shape == (2, 196, 2) and disp[0].abs().max() < 1e-12
    sol = cf.solve_motion(disp[1:], torch.ones(1, 196, dtype=torch.float64), 1 / d, K.double(), (H, W))[0]
    # first order in the motion: a 1.2 deg rotation and 3.6 cm at 2-5 m leave a few percent of second-order terms
    assert torch.allclose(sol[:3], w_true, atol=1.5e-3)
    rot_err, dir_err = cf._angle_errors(sol, E[1])
    assert rot_err < 0.1 and dir_err < 5.0


def test_layout_counts_a_long_function_and_an_inner_import(tmp_path: Path) -> None:
    """layout.code_stats on a toy package: one function of 81 lines with one uq4r import inside, one root module."""
    lay = _load("layout")
    pkg = tmp_path / "uq4r"
    pkg.mkdir()
    body = "\n".join(["def f():", "    from uq4r import x", "    import os"] + ["    y = 1"] * 78)
    (pkg / "mod.py").write_text(body + "\n")
    (tmp_path / "README.md").write_text("a\nb\n")
    stats = lay.code_stats(tmp_path)
    assert stats["root_modules"] == 1 and stats["functions_over_80_lines"] == 1
    assert stats["in_function_imports"] == 2 and stats["in_function_imports_of_uq4r"] == 1
    assert stats["readme_lines"] == 2
