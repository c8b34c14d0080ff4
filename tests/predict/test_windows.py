"""Windowed prediction: window layout, Sim(3) bookkeeping, exact chaining with an oracle, tiny-model agreement."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uq4r.io.export import world_points
from uq4r.predict import PredictOptions, Predictor
from uq4r.predict.windows import fit_overlap_sim3, predict_windows, sim3_matrix, transform_prediction, window_ranges


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


@pytest.mark.parametrize("n,window,overlap", [(5, 8, 2), (8, 8, 2), (9, 4, 1), (20, 6, 3), (11, 5, 4)])
def test_window_ranges_cover_with_overlap(n, window, overlap):
    r = window_ranges(n, window, overlap)
    assert r[0][0] == 0 and r[-1][1] == n
    assert all(b - a == min(window, n) for a, b in r)
    for (a0, b0), (a1, _b1) in zip(r, r[1:]):
        assert a0 < a1 and b0 - a1 >= overlap  # consecutive windows share at least `overlap` frames


def test_window_ranges_errors():
    with pytest.raises(ValueError, match="overlap"):
        window_ranges(10, 4, 4)
    with pytest.raises(ValueError, match="n_frames"):
        window_ranges(0, 4, 1)


class OracleWindows:
    """A stand-in predictor answering exact ground truth in each window's own frame and scale.

    The global scene: cameras E_g (frame 0 = identity), arbitrary positive depth maps, tracks
    that translate in 2D by per-frame offsets (so re-seeding a track at a hand-off frame
    reproduces it exactly), world-frame 3D tracks, and constant per-pair flow vectors. A window
    starting at global frame a answers in the camera-a frame scaled by s(a), as a real model
    would (its first view is its world, its scale is its own).
    """

    def __init__(self, T: int = 9, H: int = 14, W: int = 28, seed: int = 0) -> None:
        g = np.random.default_rng(seed)
        self.T, self.H, self.W = T, H, W
        self.options = PredictOptions(window=4, window_overlap=2, conf_percentile=20.0)
        self.E = np.tile(np.eye(4), (T, 1, 1))
        for i in range(1, T):
            self.E[i, :3, :3] = _rot(g.normal(size=3), 0.05 * i)
            self.E[i, :3, 3] = g.normal(size=3) * 0.2
        self.K = np.tile(np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]]), (T, 1, 1))
        self.depth = 1.0 + g.random((T, H, W)) * 2.0
        self.conf = 1.0 + g.random((T, H, W)) * 5.0
        self.offset = np.cumsum(g.normal(size=(T, 2)), axis=0)  # 2D track motion per frame
        self.v = g.normal(size=(T, 3)) * 0.05  # flow of pair (n, n+1)
        self.scale = 0.5 + g.random(T) * 2.0  # scale of a window starting at frame a
        self.scale[0] = 1.0

    def frames(self) -> torch.Tensor:
        x = torch.zeros(self.T, 3, self.H, self.W)
        x[:, 0, 0, 0] = (torch.arange(self.T) + 1) / 100.0
        return x

    def predict(self, frames, track_points=None, track_source=None, progress=None):
        gid = np.rint(frames[:, 0, 0, 0].numpy() * 100).astype(int) - 1
        a, n = gid[0], len(gid)
        s = self.scale[a]
        Ra, ta = self.E[a, :3, :3], self.E[a, :3, 3]
        src = self.options.track_source if track_source is None else track_source
        if track_points is None:
            track_points = np.array([[3.0, 4.0], [10.0, 2.0], [20.5, 9.0]])
        p = np.asarray(track_points, dtype=np.float64)
        canon = p - self.offset[gid[src]]  # the point's identity, independent of the seeding frame
        E = np.zeros((n, 4, 4))
        E[:, :3, :3] = self.E[gid, :3, :3] @ Ra.T
        E[:, :3, 3] = s * (self.E[gid, :3, 3] - np.einsum("nij,j->ni", E[:, :3, :3], ta))
        E[:, 3, 3] = 1
        X_g = np.stack(
            [
                canon[None, :, 0] * 0.05 + 0.01 * gid[:, None],
                canon[None, :, 1] * 0.05 + 0 * gid[:, None],
                np.full((n, len(p)), 2.0) + 0.1 * gid[:, None],
            ],
            axis=-1,
        )
        pairs_t = np.where(np.arange(n) < n - 1, gid + 1, gid[-1] - 1)
        F_g = np.where((pairs_t > gid)[:, None], self.v[gid], -self.v[np.minimum(pairs_t, self.T - 1)])
        flow = np.broadcast_to((s * F_g @ Ra.T)[:, None, None, :], (n, self.H, self.W, 3))
        return {
            "extrinsics_w2c": E.astype(np.float32),
            "intrinsics": self.K[gid].astype(np.float32),
            "depth": (s * self.depth[gid]).astype(np.float32),
            "depth_conf": self.conf[gid].astype(np.float32),
            "images": np.zeros((n, self.H, self.W, 3), np.uint8),
            "tracks_3d": (s * (X_g @ Ra.T + ta)).astype(np.float32),
            "tracks_2d": (canon[None] + self.offset[gid][:, None]).astype(np.float32),
            "track_visibility": np.ones((n, len(p)), bool),
            "track_vis_prob": np.ones((n, len(p)), np.float32),
            "track_conf": np.ones((n, len(p)), np.float32),
            "track_queries": p.astype(np.float32),
            "track_source": np.asarray(src),
            "flow": flow.astype(np.float32),
            "flow_pairs": np.stack([gid, pairs_t], -1),
            "flow_stride": np.asarray(1),
            "motion_mask": np.linalg.norm(flow, axis=-1) > 0.02,
            "metres_per_unit": np.asarray(1.0),
            "motion_threshold_m": np.asarray(0.02),
            "image_size": np.asarray([self.H, self.W]),
            "original_size": np.asarray([self.H, self.W]),
            "frame_indices": np.arange(n),
        }


def test_oracle_windows_chain_exactly_into_frame0():
    """Windows of 4 (overlap 2) over 9 frames, each in its own frame and scale, merge to the
    single-window answer: cameras, depth, 3D/2D tracks, flow and masks within 1e-4."""
    oracle = OracleWindows()
    x = oracle.frames()
    full = oracle.predict(x)
    merged = predict_windows(oracle, x, window=4, overlap=2)
    assert merged["windows"].tolist() == [[0, 4], [2, 6], [4, 8], [5, 9]]
    for key in ("extrinsics_w2c", "depth", "depth_conf", "tracks_3d", "tracks_2d", "flow", "intrinsics"):
        np.testing.assert_allclose(merged[key], full[key], atol=1e-4, rtol=1e-4, err_msg=key)
    assert (merged["motion_mask"] == full["motion_mask"]).all()
    assert merged["track_visibility"].all()
    assert merged["flow_pairs"][-1].tolist() == [8, 7] and merged["flow_pairs"][3].tolist() == [3, 4]
    # the recorded Sim(3) of window k is the inverse of the oracle's window frame change
    a = 2
    s, Ra, ta = oracle.scale[a], oracle.E[a, :3, :3], oracle.E[a, :3, 3]
    expect = np.linalg.inv(sim3_matrix(s, Ra, s * ta))
    np.testing.assert_allclose(merged["window_sim3"][1], expect, atol=1e-5)


def test_transform_prediction_round_trip_and_overlap_fit():
    oracle = OracleWindows(T=4)
    pred = oracle.predict(oracle.frames())
    R, t, s = _rot(np.array([0.3, -1.0, 0.2]), 0.7), np.array([0.5, -0.2, 1.0]), 1.7
    moved = transform_prediction(pred, s, R, t)
    # the same pixels' world points move by exactly that Sim(3)
    p0 = world_points(pred["depth"], pred["intrinsics"], pred["extrinsics_w2c"])
    p1 = world_points(moved["depth"], moved["intrinsics"], moved["extrinsics_w2c"])
    np.testing.assert_allclose(p1, s * p0 @ R.T + t, atol=1e-4)
    s2, R2, t2, resid = fit_overlap_sim3(pred, moved)  # fit maps `moved` back onto `pred`
    back = transform_prediction(moved, s2, R2, t2)
    np.testing.assert_allclose(back["extrinsics_w2c"], pred["extrinsics_w2c"], atol=1e-4)
    np.testing.assert_allclose(back["tracks_3d"], pred["tracks_3d"], atol=1e-4)
    assert s2 == pytest.approx(1 / s, rel=1e-5) and resid < 1e-4
    with pytest.raises(ValueError, match="s > 0"):
        transform_prediction(pred, -1.0, R, t)


@pytest.fixture(scope="module")
def tiny_predictor():
    torch.manual_seed(0)
    return Predictor("uq4r_tiny", device="cpu", track_grid=3, flow_stride=4, window=4, window_overlap=2)


def _synthetic_frames(T: int, size: int = 28) -> torch.Tensor:
    from uq4r.registry import DATASETS

    ds = DATASETS.build({"name": "synthetic", "num_clips": 1, "num_views": T, "height": size, "width": size, "seed": 3})
    return ds[0]["images"]


def test_single_window_equals_predict(tiny_predictor):
    x = _synthetic_frames(3)
    a = tiny_predictor.predict(x)
    b = tiny_predictor.predict_video(x)
    assert b["windows"].tolist() == [[0, 3]]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_tiny_model_windows_agree_with_single_window_on_overlap(tiny_predictor):
    """A synthetic 6-frame clip, windows of 4 with 2 shared: after the Sim(3) the second window's
    overlap points sit close to the single-window prediction of those frames.

    Tolerance: the untrained tiny model sees different context in the two runs, so only the
    alignment's own promise is checked -- the RMS distance between the aligned and the
    single-window points of the overlap is below 25 % of the scene's median point distance
    (measured: 0.30 vs 1.71, i.e. 18 %) and no worse than without alignment (0.38)."""
    x = _synthetic_frames(6)
    full = tiny_predictor.predict(x)
    merged = tiny_predictor.predict_video(x)
    assert merged["windows"].tolist() == [[0, 4], [2, 6]]
    for key in ("depth", "tracks_3d", "flow", "extrinsics_w2c"):
        assert merged[key].shape == full[key].shape and np.isfinite(merged[key]).all()
    # frames 0..3 come from window 0, whose frame is the single window's frame: identical context
    # differs (4 vs 6 views), so compare the aligned overlap of window 1 against the full run.
    win1 = tiny_predictor.predict(x[2:6])
    ref = {k: full[k][2:4] for k in ("depth", "intrinsics", "extrinsics_w2c", "depth_conf")}
    raw = {k: win1[k][:2] for k in ref}
    s, R, t, resid = fit_overlap_sim3(ref, raw)
    p_ref = world_points(ref["depth"], ref["intrinsics"], ref["extrinsics_w2c"])
    p_raw = world_points(raw["depth"], raw["intrinsics"], raw["extrinsics_w2c"])
    p_al = s * p_raw @ R.T + t
    scene = float(np.median(np.linalg.norm(p_ref, axis=-1)))
    rms = lambda p: float(np.sqrt(np.mean(np.sum((p - p_ref) ** 2, axis=-1))))  # noqa: E731
    err_al, err_raw = rms(p_al), rms(p_raw)
    print(f"tiny-model overlap: RMS |aligned - single| = {err_al:.4f}, unaligned {err_raw:.4f}, scene {scene:.4f}")
    assert err_al <= err_raw + 1e-6
    assert err_al < 0.25 * scene, (err_al, scene)
    # the merged run fits window 1 onto window 0's (not the full run's) frames 2..3
    s0, R0, t0, _ = fit_overlap_sim3({k: merged[k][2:4] for k in ref}, raw)
    np.testing.assert_allclose(merged["window_sim3"][1], sim3_matrix(s0, R0, t0), atol=1e-5)
    np.testing.assert_allclose(merged["depth"][4:], s0 * win1["depth"][2:], rtol=1e-5)
