"""``uq4r eval --benchmark worldtrack``: reader, official / strict numbers, CLI, against hand computations.

The expected numbers are written here from the definitions of St4RTrack's evaluator
(HavenFeng/St4RTrack, mirror zhaoliangzhang/St4RTrack: ``dust3r/track_eval.py``,
``dust3r/track_eval_util.py``, ``dust3r/datasets/tapvid3d.py::load_npz_data``): median scale of
norms per sequence, APD = mean over 0.1/0.3/0.5/1.0 m of the share with distance <= thr, dynamic
= GT path > 0.01 m with its own scale, the dynamic EPE's mean divided by all sequences.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from uq4r.eval.worldtrack_data import find_subsets, natural_key, query_pixels, read_sequence
from uq4r.eval.worldtrack_metrics import aggregate_sequences, score_sequence

H, W, T, N = 36, 48, 6, 10
FX, FY, CX, CY = 40.0, 42.0, 23.5, 17.5
THRESHOLDS = (0.1, 0.3, 0.5, 1.0)


# ----------------------------------------------------------------------------- toy release tree
def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _pose(t: int, moving: bool, seed: int) -> np.ndarray:
    """A world-to-camera extrinsic; a moving camera turns and slides with t."""
    E = np.eye(4)
    E[:3, :3] = _rot(1, 0.3 + seed * 0.1 + (0.05 * t if moving else 0.0)) @ _rot(0, 0.2)
    E[:3, 3] = [0.5 + (0.1 * t if moving else 0.0), -0.2, 1.0 + seed * 0.3]
    return E


def _write_sequence(path: Path, seed: int, n_moving: int, extrinsics: bool, moving_camera: bool) -> np.ndarray:
    """Write one release npz; return its GT tracks (T, N, 3) in frame 0's camera and visibility[0] (N,)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, W - 1.0, N)
    v = rng.uniform(0.0, H - 1.0, N)
    z = rng.uniform(2.0, 5.0, N)
    p0 = np.stack([(u - CX) / FX * z, (v - CY) / FY * z, z], axis=-1)  # frame-0 camera
    vel = np.zeros((N, 3))
    vel[:n_moving] = rng.normal(0.0, 0.08, (n_moving, 3))
    cam0 = p0[None] + np.arange(T)[:, None, None] * vel[None]  # (T, N, 3) in frame 0's camera
    vis = rng.uniform(size=(T, N)) > 0.3
    vis[0, :2] = [False, True]
    if extrinsics:
        E = np.stack([_pose(t, moving_camera, seed) for t in range(T)])
        world = np.einsum("ij,tnj->tni", np.linalg.inv(E[0])[:3, :3], cam0) + np.linalg.inv(E[0])[:3, 3]
        xyz = np.einsum("tij,tnj->tni", E[:, :3, :3], world) + E[:, None, :3, 3]
    else:
        xyz = cam0
    frames = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(T)]
    jpeg = np.array([cv2.imencode(".jpg", f)[1].tobytes() for f in frames])
    arrays = {
        "images_jpeg_bytes": jpeg,
        "tracks_XYZ": xyz.astype(np.float32),
        "visibility": vis,
        "fx_fy_cx_cy": np.array([FX, FY, CX, CY], dtype=np.float32),
    }
    if extrinsics:
        arrays["extrinsics_w2c"] = E.astype(np.float32)
    np.savez(path, **arrays)
    # the GT the evaluator should see: float32 file values, rebased
    return cam0, vis[0]


def _toy_tree(root: Path, subsets: tuple[str, ...] = ("pstudio_mini", "po_mini", "ds_mini", "adt_mini")) -> dict:
    """4 subsets, listed in natural order; pstudio's seq2 (before seq10) has no moving point under a moving camera."""
    spec = {
        "pstudio_mini": [("seq2", 2, 0, True, True), ("seq10", 1, 4, False, False)],
        "po_mini": [("a", 3, 5, True, True)],
        "ds_mini": [("b", 4, 6, True, False)],
        "adt_mini": [("c", 5, 3, True, True), ("d", 6, 7, False, False)],
    }
    gts: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    for folder in subsets:
        (root / folder).mkdir(parents=True)
        for name, seed, n_mov, ext, mov_cam in spec[folder]:
            cam0, vis0 = _write_sequence(root / folder / f"{name}.npz", seed, n_mov, ext, mov_cam)
            gts.setdefault(folder, []).append((name, cam0, vis0))
    return gts


# ----------------------------------------------------------------------------- hand definitions
def _norms(x: np.ndarray) -> list[float]:
    return [math.sqrt(float(a) ** 2 + float(b) ** 2 + float(c) ** 2) for a, b, c in x.reshape(-1, 3)]


def _hand_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    g = [max(n, 1e-12) for n in _norms(gt)]
    p = [max(n, 1e-12) for n in _norms(pred)]
    return statistics.median(g) / max(statistics.median(p), 1e-12)


def _hand_apd_epe(pred: np.ndarray, gt: np.ndarray, thresholds=THRESHOLDS) -> tuple[float, float]:
    s = _hand_scale(pred, gt)
    d = _norms(s * pred - gt)
    apd = sum(sum(1 for e in d if e <= thr) / len(d) for thr in thresholds) / len(thresholds) * 100
    return apd, sum(d) / len(d)


def _hand_zero_motion(gt: np.ndarray) -> dict[str, float]:
    """Zero motion under the official definitions, written out by hand for GT (T, M, 3)."""
    pred = np.repeat(gt[:1], gt.shape[0], axis=0)
    out = {}
    out["point_apd"], out["point_epe"] = _hand_apd_epe(pred, gt)
    path = np.array([sum(_norms(gt[1:, m] - gt[:-1, m])) for m in range(gt.shape[1])])
    dyn = path > 0.01
    out["dyn_point_apd"], out["dyn_point_epe"] = (
        _hand_apd_epe(pred[:, dyn], gt[:, dyn]) if dyn.any() else (math.nan,) * 2
    )
    # zero flow: every scale leaves it 0, so its error is the GT flow's length
    flow = [(t, n) for t in range(gt.shape[0]) for n in _norms(gt[t] - gt[0])]
    d_all = [n for _, n in flow]
    out["flow_tau"], out["flow_epe"] = sum(n <= 0.1 for n in d_all) / len(d_all) * 100, sum(d_all) / len(d_all)
    mov = [n for t, n in flow if t >= 1 and n > 0.02]
    sta = [n for t, n in flow if t >= 1 and n <= 0.02]
    out["flow_moving_tau"] = sum(n <= 0.1 for n in mov) / len(mov) * 100 if mov else math.nan
    out["flow_moving_epe"] = sum(mov) / len(mov) if mov else math.nan
    out["flow_static_tau"] = sum(n <= 0.1 for n in sta) / len(sta) * 100 if sta else math.nan
    out["flow_static_epe"] = sum(sta) / len(sta) if sta else math.nan
    out["dynamic"] = bool(dyn.any())
    return out


# ----------------------------------------------------------------------------- unit tests
def test_ties_at_thresholds_count_and_scale_is_median_ratio():
    """Distances exactly 0.1/0.3/0.5/1.0 m count (<=): APD (2+3+4+5)/20 = 70 %, not 50 % as with <."""
    gt = np.array([[[0, 0, 1.0], [0, 0, 2.0], [0, 0, 10.0], [0, 0, 20.0], [0, 0, 30.0]]])
    pred = gt + np.array([[[0.1, 0, 0], [0.3, 0, 0], [0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]]])
    assert _hand_scale(pred, gt) == 1.0
    for protocol in ("official", "strict"):
        r = score_sequence(pred, np.zeros_like(gt), gt, protocol)
        assert r["point_apd"] == pytest.approx(70.0, abs=1e-12)
        assert r["point_epe"] == pytest.approx((0.1 + 0.3 + 0.5 + 1.0) / 5, abs=1e-12)
        assert math.isnan(r["dyn_point_apd"])  # one frame: nothing moves


def test_flow_tau_tie_and_zero_motion_cannot_pass_moving_flow():
    """A GT flow of exactly 0.1 m is within tau for zero motion; pooled flow collapses, moving flow does not."""
    gt = np.zeros((4, 6, 3))
    gt[:, :, 2] = np.arange(1, 7)  # static points at z = 1..6
    gt[1:, 0, 0] = 0.1  # one point moves 0.1 m at t = 1 and stays there
    gt[:, 1, 0] = np.arange(4) * 0.5  # one point moves 0.5 m per frame
    pred_pts, pred_flow = np.repeat(gt[:1], 4, axis=0), np.zeros_like(gt)
    r = score_sequence(pred_pts, pred_flow, gt, "official")
    # pooled: 24 vectors, 3 with error 0.5/1.0/1.5 > 0.1: tau = 21/24
    assert r["flow_tau"] == pytest.approx(21 / 24 * 100)
    # moving pairs (t >= 1, |GT flow| > 0.02): 3 of point 0 (all exactly 0.1) + 3 of point 1
    assert r["flow_moving_tau"] == pytest.approx(3 / 6 * 100)
    assert r["flow_moving_epe"] == pytest.approx((0.3 + 0.5 + 1.0 + 1.5) / 6)
    assert r["flow_static_tau"] == 100.0 and r["flow_static_epe"] == 0.0
    # a model predicting the GT flow exactly on the moving points beats it; the pooled number barely moves
    perfect = gt - gt[:1]
    rp = score_sequence(gt, perfect, gt, "official")
    assert rp["flow_moving_tau"] == 100.0 and rp["flow_moving_epe"] == pytest.approx(0.0, abs=1e-12)
    # static pairs: predicted motion in model units, scaled by the points' median scale (here 2)
    half, drift = gt * 0.5, perfect * 0.5
    drift[1:, 2:, 0] = 0.0625  # 0.125 m after scaling: outside tau@0.1
    rs = score_sequence(half, drift, gt, "official")
    assert _hand_scale(half, gt) == 2.0
    assert rs["flow_static_tau"] == 0.0 and rs["flow_static_epe"] == pytest.approx(0.125)
    assert rs["flow_moving_epe"] == pytest.approx(0.0, abs=1e-12)


def test_nan_prediction_official_apd0_epe_inf_strict_counts_a_miss():
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 1, (3, 5, 3)) + np.array([0, 0, 4.0])
    pred = gt * 0.5
    pred[1, 2, 0] = np.nan
    off = score_sequence(pred, gt - gt[:1], gt, "official")
    assert off["point_apd"] == 0.0 and off["point_epe"] == math.inf
    strict = score_sequence(pred, gt - gt[:1], gt, "strict")
    ok = np.isfinite(pred).all(-1)
    s = statistics.median(_norms(gt)) / statistics.median(_norms(pred[ok]))
    d = np.array(_norms(s * pred[ok] - gt[ok]))
    want_apd = np.mean([(d <= t).sum() / 15 for t in THRESHOLDS]) * 100  # the NaN point is a miss of 15
    assert strict["point_apd"] == pytest.approx(want_apd)
    assert strict["point_epe"] == pytest.approx(d.mean())
    assert strict["nonfinite_pct"] == pytest.approx(100 / 15)
    agg = aggregate_sequences([off, score_sequence(gt, gt - gt[:1], gt, "official")], "official")
    assert agg["point_epe"] == math.inf and agg["point_apd"] == pytest.approx(50.0)


def test_sequence_without_moving_points_counts_as_zero_in_official_dynamic_epe():
    """Official: dyn EPE = sum over sequences with one / all sequences (25 % apart here); strict drops it."""
    a = {"point_apd": 60.0, "point_epe": 0.2, "dyn_point_apd": 40.0, "dyn_point_epe": 0.4, "num_dynamic": 3}
    b = {"point_apd": 80.0, "point_epe": 0.1, "dyn_point_apd": math.nan, "dyn_point_epe": math.nan, "num_dynamic": 0}
    c = {"point_apd": 70.0, "point_epe": 0.3, "dyn_point_apd": 50.0, "dyn_point_epe": 0.2, "num_dynamic": 5}
    off = aggregate_sequences([a, b, c, a], "official")
    assert off["dyn_point_epe"] == pytest.approx((0.4 + 0.2 + 0.4) / 4)
    assert off["dyn_point_apd"] == pytest.approx((40 + 50 + 40) / 3)
    strict = aggregate_sequences([a, b, c, a], "strict")
    assert strict["dyn_point_epe"] == pytest.approx((0.4 + 0.2 + 0.4) / 3)
    assert off["point_epe"] == strict["point_epe"] == pytest.approx((0.2 + 0.1 + 0.3 + 0.2) / 4)
    assert off["num_dynamic_sequences"] == 3 and off["num_sequences"] == 4


def test_reader_rebases_to_frame0_natural_order_and_query_pixels(tmp_path):
    gts = _toy_tree(tmp_path / "worldtrack_release")
    found, notes = find_subsets(tmp_path)
    assert notes == [] and list(found) == ["pstudio", "po", "dr", "adt"]
    assert [p.stem for p in found["pstudio"]] == ["seq2", "seq10"]
    assert sorted(["s10", "s9", "s100"], key=natural_key) == ["s9", "s10", "s100"]
    for folder, key in (("po_mini", "po"), ("adt_mini", "adt")):
        seq = read_sequence(found[key][0], 64)
        _, cam0, vis0 = gts[folder][0]
        assert seq.tracks.shape == (T, N, 3)
        np.testing.assert_allclose(seq.tracks, cam0, atol=2e-5)  # float32 file values
        np.testing.assert_array_equal(seq.visibility[0], vis0)
    seq = read_sequence(found["po"][0], 4)
    assert seq.images.shape == (4, H, W, 3) and seq.tracks.shape[0] == 4
    # frame-0 projection, scaled to a 28 x 28 model image: official truncates, strict keeps the centre mapping
    px_o, idx = query_pixels(seq, 28, 28, "official")
    px_s, idx_s = query_pixels(seq, 28, 28, "strict")
    X = seq.tracks[0, idx]
    u = X[:, 0] / (X[:, 2] + 1e-8) * FX + CX
    v = X[:, 1] / (X[:, 2] + 1e-8) * FY + CY
    np.testing.assert_array_equal(idx, idx_s)
    np.testing.assert_allclose(px_o, np.floor(np.stack([u * 28 / W, v * 28 / H], -1)), atol=0)
    np.testing.assert_allclose(px_s, np.stack([(u + 0.5) * 28 / W - 0.5, (v + 0.5) * 28 / H - 0.5], -1), atol=1e-4)
    assert set(idx) == set(np.flatnonzero(seq.visibility[0]))


def test_reader_errors_name_the_file(tmp_path):
    from uq4r.errors import UserError

    with pytest.raises(UserError, match="no WorldTrack sequences"):
        find_subsets(tmp_path)
    (tmp_path / "po_mini").mkdir()
    arrays = {"tracks_XYZ": np.ones((2, 3, 3)), "visibility": np.ones((2, 3), bool), "fx_fy_cx_cy": np.ones(4)}
    np.savez(tmp_path / "po_mini" / "x.npz", images_jpeg_bytes=np.array([b"ab", None], dtype=object), **arrays)
    with pytest.raises(ValueError, match=r"x\.npz: .*allow_pickle=False"):
        read_sequence(tmp_path / "po_mini" / "x.npz")
    np.savez(tmp_path / "po_mini" / "y.npz", tracks_XYZ=np.zeros((2, 3, 3)))
    with pytest.raises(KeyError, match=r"y\.npz: missing key"):
        read_sequence(tmp_path / "po_mini" / "y.npz")


class _EchoModel(torch.nn.Module):
    """Duck-typed model whose point answer is the query (u, v, t): shows which pixel and target each query asked."""

    class _Backbone:
        patch_size = 14

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.backbone = self._Backbone()
        self.encodes = 0
        self.queries = 0

    def encode(self, images):
        self.encodes += 1
        return images.shape

    def query(self, enc, uv, s, t, chunk_size=None):
        self.queries += 1
        pt = torch.cat([uv, t[..., None].float()], dim=-1)
        return type("Q", (), {"require": lambda self_, name: pt if name == "point" else pt * 0})()


def test_model_is_queried_once_per_sequence_at_the_official_pixels(tmp_path):
    from uq4r.eval.worldtrack import predict_tracks

    _toy_tree(tmp_path, ("po_mini",))
    seq = read_sequence(next((tmp_path / "po_mini").glob("*.npz")))
    px, idx = query_pixels(seq, 28, 28, "official")
    m = _EchoModel()
    images = torch.rand(T, 3, 28, 28)
    pts, flw = predict_tracks(m, images, px)
    assert m.encodes == 1 and m.queries == 1 and pts.shape == (T, idx.size, 3)
    back = (pts[..., :2] + 1) / 2 * 28 - 0.5  # align_corners=False normalized -> pixel
    np.testing.assert_allclose(back, np.broadcast_to(px, back.shape), atol=1e-4)
    np.testing.assert_array_equal(pts[..., 2], np.broadcast_to(np.arange(T)[:, None], (T, idx.size)))


# ----------------------------------------------------------------------------- end to end
def test_cli_worldtrack_toy_tree_zero_motion_equals_hand_computation(tmp_path, capsys):
    from uq4r.eval.cli import main as eval_main

    root = tmp_path / "worldtrack_release"
    gts = _toy_tree(root)
    out = tmp_path / "ev"
    argv = ["uq4r_tiny", "--benchmark", "worldtrack", "--data-root", str(tmp_path), "--out", str(out)]
    rc = eval_main([*argv, "--worldtrack-max-side", "28", "--device", "cpu"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "| Method | PStudio |" in text and "Macro Avg." in text and "| zero_motion |" in text
    res = json.loads((out / "eval.json").read_text())
    assert set(res) == {"untrained", "zero_motion"}
    subset_of = {"pstudio_mini": "pstudio", "po_mini": "po", "ds_mini": "dr", "adt_mini": "adt"}
    keys = ("point_apd", "point_epe", "dyn_point_apd", "dyn_point_epe", "flow_tau", "flow_epe")
    keys += ("flow_moving_tau", "flow_moving_epe", "flow_static_tau", "flow_static_epe")
    macro = {k: [] for k in keys}
    for folder, seqs in gts.items():
        hand = [_hand_zero_motion(cam0[:, vis0]) for _, cam0, vis0 in seqs]
        got = res["zero_motion"][subset_of[folder]]
        n = len(hand)
        for k in keys:
            vals = [h[k] for h in hand if not math.isnan(h[k])]
            if k in ("point_epe", "dyn_point_epe"):
                want = sum(vals) / n  # official: divided by all sequences
            else:
                want = sum(vals) / len(vals)
            assert got[k] == pytest.approx(want, rel=1e-5, abs=1e-5), (folder, k)
            macro[k].append(want)
    for k in keys:
        assert res["zero_motion"][k] == pytest.approx(sum(macro[k]) / 4, rel=1e-5, abs=1e-5), k
    # the no-moving-point sequence of pstudio counts as 0 in its dynamic EPE
    assert res["zero_motion"]["pstudio"]["num_dynamic_sequences"] == 1
    model = res["untrained"]
    assert all(model[s]["num_sequences"] == len(gts[f]) for f, s in subset_of.items())
    assert all(isinstance(model[k], float) and math.isfinite(model[k]) for k in keys)
    per = json.loads((out / "per_sequence.json").read_text())
    assert [r["sequence"] for r in per["untrained"]["pstudio"]] == ["seq2", "seq10"]


def test_cli_worldtrack_missing_subsets_noted_and_empty_tree_one_line_error(tmp_path, capsys):
    from uq4r.eval.cli import main as eval_main

    _toy_tree(tmp_path, ("po_mini", "adt_mini"))
    base = ["uq4r_tiny", "--benchmark", "worldtrack", "--device", "cpu", "--worldtrack-max-side", "28"]
    base += ["--worldtrack-protocol", "strict", "--worldtrack-max-sequences", "1"]
    rc = eval_main([*base, "--data-root", str(tmp_path), "--out", str(tmp_path / "o")])
    cap = capsys.readouterr()
    assert rc == 0
    assert "subset pstudio" in cap.err and "subset dr" in cap.err and "Protocol: strict" in cap.out
    res = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert set(res["zero_motion"]) >= {"po", "adt"} and "pstudio" not in res["zero_motion"]
    empty = tmp_path / "empty"
    empty.mkdir()
    rc = eval_main([*base, "--data-root", str(empty), "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no WorldTrack sequences" in err[0]
