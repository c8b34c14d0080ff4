"""``uq4r eval --benchmark video_depth``: CUT3R's video-depth evaluator, option by option.

Expected numbers come from the definitions of CUT3R/CUT3R ``eval/video_depth/tools.py``
``depth_evaluation`` and ``eval/video_depth/eval_depth.py`` written out here (not from
uq4r.eval.metrics): valid = gt > 0 and gt < 70 m on Sintel, aligned depth clamped to <= 70 m
(Sintel's ``post_clip_max``), ``median`` = torch.median (lower middle), ``scale`` = 10 reweighted
least-squares steps from mean(gt) / mean(pred), ``scale&shift`` = Adam (lr 1e-4, 1000 steps) on
the L1 loss from the median scale, sequences weighted by valid pixels (``np.average(...,
weights=valid_pixels)``). The toy folder follows MPI-Sintel's ``sintel_io.py`` (see
tests/eval/test_eval_camera_benchmark.py for the writers and their source).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_eval_camera_benchmark import write_sintel

from uq4r.eval.metrics import irls_scale, lower_median, video_depth_metrics
from uq4r.eval.video_depth import aggregate_depth


# ----------------------------------------------------------------------------- independent definitions
def cut3r_scale(p: np.ndarray, g: np.ndarray) -> float:
    s = g.mean() / p.mean()
    for _ in range(10):
        w = 1.0 / (np.abs(s * p - g) + 1e-8)
        s = np.sum(w * p * g) / np.sum(w * p * p)
    return max(float(s), 1e-3)


def cut3r_adam_l1(p: np.ndarray, g: np.ndarray, s: float, t: float = 0.0, lr: float = 1e-4) -> tuple[float, float]:
    """Adam by its equations (Kingma & Ba, torch defaults b1 0.9, b2 0.999, eps 1e-8) on sum |s p + t - g|."""
    x = np.array([s, t])
    m = np.zeros(2)
    v = np.zeros(2)
    prev = None
    for k in range(1, 1001):
        r = x[0] * p + x[1] - g
        loss = np.abs(r).sum()
        grad = np.array([np.sum(np.sign(r) * p), np.sum(np.sign(r))])
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad**2
        x = x - lr * (m / (1 - 0.9**k)) / (np.sqrt(v / (1 - 0.999**k)) + 1e-8)
        if prev is not None and abs(prev - loss) < 1e-6:
            break
        prev = loss
    return float(x[0]), float(x[1])


def cut3r_metrics(p: np.ndarray, g: np.ndarray, s: float, t: float = 0.0, clip: float | None = None) -> tuple:
    a = s * p + t
    if clip is not None:
        a = np.minimum(a, clip)
    rel = float(np.mean(np.abs(a - g) / g))
    a = np.maximum(a, 1e-5)
    return rel, float(np.mean(np.maximum(a / g, g / a) < 1.25))


# ----------------------------------------------------------------------------- one sequence
def test_median_is_torch_lower_middle_for_even_counts() -> None:
    g = np.array([1.0, 2.0, 3.0, 4.0])
    p = np.ones(4)
    assert float(lower_median(g)) == 2.0  # numpy's median would be 2.5
    r = video_depth_metrics(p, g, align="median", max_depth=None)
    assert r["scale"] == 2.0
    assert r["abs_rel"] == pytest.approx(np.mean([1 / 1, 0, 1 / 3, 2 / 4]), abs=1e-12)  # = 0.458333
    numpy_median_rel = np.mean(np.abs(2.5 - g) / g)  # 0.489583: what the mean-of-middles median gives
    assert r["abs_rel"] != pytest.approx(numpy_median_rel, abs=1e-3)


def test_70m_cap_and_post_clip() -> None:
    g = np.array([10.0, 20.0, 69.0, 80.0])
    p = np.array([10.0, 20.0, 100.0, 5.0])
    r = video_depth_metrics(p, g, align="metric", max_depth=70, post_clip_max=70)
    assert r["valid_pixels"] == 3  # 80 m is not < 70 m
    assert r["abs_rel"] == pytest.approx((0 + 0 + 1 / 69) / 3, abs=1e-12)  # 100 clamped to 70
    r = video_depth_metrics(p, g, align="metric", max_depth=70, post_clip_max=None)
    assert r["abs_rel"] == pytest.approx((0 + 0 + 31 / 69) / 3, abs=1e-12)
    r = video_depth_metrics(p, g, align="metric", max_depth=None, post_clip_max=None)
    assert r["valid_pixels"] == 4 and r["abs_rel"] == pytest.approx((31 / 69 + 75 / 80) / 4, abs=1e-12)
    # a negative aligned depth is floored at 1e-5 before delta (never an inlier), not before AbsRel
    r = video_depth_metrics(np.array([-1.0, 1.0]), np.array([1.0, 1.0]), align="metric", max_depth=None)
    assert (r["abs_rel"], r["delta1"]) == pytest.approx((1.0, 0.5), abs=1e-12)


def test_three_alignments_on_the_same_depths() -> None:
    rng = np.random.default_rng(0)
    g = rng.uniform(1, 60, 500)
    p = 0.2 * g * np.exp(rng.normal(0, 0.2, 500)) + 0.5  # scale 0.2, a shift, log-normal noise
    s_med = float(np.sort(p)[249])
    s_med = float(np.sort(g)[249]) / s_med  # lower middle of 500 values
    s_irls = cut3r_scale(p, g)
    s_l1, t_l1 = cut3r_adam_l1(p, g, s_med)
    assert irls_scale(p, g) == pytest.approx(s_irls, rel=1e-10)
    assert abs(s_l1 - s_med) <= 0.1 + 1e-9 and abs(t_l1) <= 0.1 + 1e-9  # 1000 Adam steps of ~1e-4 each
    got = {a: video_depth_metrics(p, g, align=a, max_depth=70) for a in ("median", "scale", "scale&shift")}
    want = {
        "median": cut3r_metrics(p, g, s_med),
        "scale": cut3r_metrics(p, g, s_irls),
        "scale&shift": cut3r_metrics(p, g, s_l1, t_l1),
    }
    assert (got["scale&shift"]["scale"], got["scale&shift"]["shift"]) == pytest.approx((s_l1, t_l1), rel=1e-9, abs=1e-9)
    assert got["median"]["scale"] == s_med and got["scale"]["scale"] == pytest.approx(s_irls, rel=1e-10)
    for a in got:
        assert (got[a]["abs_rel"], got[a]["delta1"]) == pytest.approx(want[a], abs=1e-9)
    assert len({round(got[a]["abs_rel"], 6) for a in got}) == 3  # three different numbers


# ----------------------------------------------------------------------------- over sequences
def test_pixel_vs_sequence_weighting() -> None:
    rng = np.random.default_rng(1)
    seqs, rels, counts = {}, [], []
    for k, n in enumerate((50, 400)):
        g = rng.uniform(1, 60, n)
        p = g * np.exp(rng.normal(0, 0.1 + 0.3 * k, n))
        s = float(np.sort(g)[(n - 1) // 2] / np.sort(p)[(n - 1) // 2])
        rels.append(cut3r_metrics(p, g, s)[0])
        counts.append(n)
        seqs[str(k)] = video_depth_metrics(p, g, align="median", max_depth=70)
    pix = aggregate_depth(seqs, "pixels")
    seq = aggregate_depth(seqs, "sequences")
    assert pix["abs_rel"] == pytest.approx(np.average(rels, weights=counts), abs=1e-12)
    assert seq["abs_rel"] == pytest.approx(np.mean(rels), abs=1e-12)
    assert abs(pix["abs_rel"] - seq["abs_rel"]) > 0.02
    assert pix["valid_pixels"] == 450


# ----------------------------------------------------------------------------- CLI on a Sintel folder
def test_cli_video_depth_on_sintel_layout(tmp_path: Path) -> None:
    from uq4r.data.sintel import read_dpt
    from uq4r.eval.cli import main

    names = ("alley_1", "alley_2")
    write_sintel(tmp_path / "sintel", names, T=3)
    gts = {
        n: np.stack([read_dpt(p).numpy() for p in sorted((tmp_path / "sintel/training/depth" / n).glob("*.dpt"))])
        for n in names
    }
    res = {}
    for opts in ([], ["--video-depth-align", "median", "--video-depth-weighting", "sequences"]):
        out = tmp_path / f"out{len(opts)}"
        argv = ["uq4r_tiny", "--benchmark", "video_depth", "--data-root", str(tmp_path / "sintel"), "--out", str(out)]
        assert main([*argv, "--max-side", "56", "--device", "cpu", *opts]) == 0
        res[len(opts)] = json.loads((out / "eval.json").read_text())
    default, alt = res[0], res[4]
    protocol = json.loads((tmp_path / "out0" / "per_sequence.json").read_text())["protocol"]
    assert protocol["sequences"] == list(names)  # every sequence (CUT3R's Sintel launcher)
    assert (protocol["align"], protocol["max_depth"], protocol["post_clip_max"]) == ("scale", 70.0, 70.0)
    assert set(default) == {"untrained", "constant"}
    # the constant row by hand: only gt < 70 m counts, then CUT3R's scale (default) or median
    rel_scale, rel_med, counts = [], [], []
    for n in names:
        g = gts[n].astype(np.float64).ravel()
        g = g[(g > 0) & (g < 70)]
        ones = np.ones_like(g)
        rel_scale.append(cut3r_metrics(ones, g, cut3r_scale(ones, g), clip=70)[0])
        rel_med.append(cut3r_metrics(ones, g, float(np.sort(g)[(g.size - 1) // 2]), clip=70)[0])
        counts.append(g.size)
    assert default["constant"]["valid_pixels"] == sum(counts) < 2 * 3 * 24 * 40
    assert default["constant"]["abs_rel"] == pytest.approx(np.average(rel_scale, weights=counts), abs=1e-6)
    assert alt["constant"]["abs_rel"] == pytest.approx(np.mean(rel_med), abs=1e-6)
    for r in (default, alt):
        assert math.isfinite(r["untrained"]["abs_rel"]) and 0 <= r["untrained"]["sintel"]["delta1"] <= 1
    per = json.loads((tmp_path / "out0" / "per_sequence.json").read_text())["per_sequence"]
    assert set(per["untrained"]) == set(names)
    assert all(per["untrained"][n]["scale"] > 0 for n in names)
