"""Long inputs: overlapping windows, each predicted on its own, chained into frame 0's coordinates.

Every window is a separate clip for the model, so its outputs live in *its* first frame's
camera and at *its* scale. Window k is mapped into the frame (and scale) of the first
window by the Sim(3) ``X_0 = s R X_k + t`` fitted with Umeyama (``uq4r.geometry.align.umeyama``)
on the overlapping frames' dense world points: the same pixel of the same frame is one
correspondence, so no matching is needed. Points with low depth confidence (below the
``conf_percentile`` of either window) are left out of the fit.

How each product is merged (a frame belongs to the earliest window that holds it):

- cameras, depth, depth confidence, images: from the owning window, after the Sim(3)
  (``R_c' = R_c R^T``, ``t_c' = s t_c - R_c R^T t``; depth times ``s``);
- scene flow of pair (n, n+1): from the earliest window holding both frames, rotated and
  scaled (``s R dP``); the clip's last frame uses the last window's reverse pair; motion
  masks are recomputed from the merged flow;
- tracks: window k re-seeds the tracks at the last frame it shares with window k-1 (the
  hand-off frame), from their 2D positions there; 3D positions go through the Sim(3).

Limits: windows must overlap by at least one frame (>= 3 recommended: the fit uses the
overlap's points, and a single frame's points can be nearly planar); errors of the fit
accumulate along the chain (no global optimisation, no loop closure); a track occluded at a
hand-off frame is marked invisible from there on (its 2D position there is a guess);
points that leave the view are not re-found later; the track source frame must lie in
the first window.

Streaming (``WindowStream``): windows are predicted one after another from any frame source
(``len`` + ``read(a, b)``, e.g. ``uq4r.predict.frames.FrameSource``), and each window hands
out a chunk of consecutive frames whose every product is final (a frame's flow of pair
(n, n+1) comes from the next window when n is a window's last frame, so a chunk ends one
frame early). What is held between windows is bounded by the window: the overlap frames'
depth, cameras and confidences for the next fit, the hand-off frame's tracks, and the one
frame waiting for its flow. ``predict_windows`` collects the chunks into one dict.

View 0 of the input is the world: the first window's view 0 is the identity (the model
rebases its cameras, ``uq4r.heads.camera.rebase_to_first_view``) and every later window is
moved into that frame, so the merged ``extrinsics_w2c[0]`` is the identity.

Outputs of other heads (``heads.<key>.tracks``, ``heads.<key>.flow``, ``dense.<key>``,
``uq4r.predict.predictor``) are merged like the tracks, the flow and the per-frame maps, but
kept as each window's model gave them: their meaning (a point? a probability?) is the head's,
so no Sim(3) is applied to them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch

from uq4r.geometry.align import umeyama
from uq4r.geometry.motion import motion_masks_from_flow
from uq4r.io.export import world_points

__all__ = [
    "STATIC_KEYS",
    "window_ranges",
    "sim3_matrix",
    "transform_prediction",
    "fit_overlap_sim3",
    "predict_windows",
    "WindowStream",
]

_PER_FRAME = ("images", "extrinsics_w2c", "intrinsics", "depth", "depth_conf")
_TRACK = ("tracks_3d", "tracks_2d", "track_visibility", "track_vis_prob", "track_conf")
_FIT = ("depth", "intrinsics", "extrinsics_w2c", "depth_conf")
# keys a window's predictions carry once, not per frame (the writer adds the stitch's own two)
STATIC_KEYS = (
    "track_queries",
    "track_source",
    "flow_stride",
    "metres_per_unit",
    "motion_threshold_m",
    "image_size",
    "original_size",
)


def _frame_keys(pred: dict[str, Any]) -> tuple[list[str], list[str], list[str]]:
    """(per-frame keys, track keys, flow keys) of a window's prediction, other heads' outputs included."""
    per = [k for k in _PER_FRAME if k in pred] + sorted(k for k in pred if k.startswith("dense."))
    track = list(_TRACK) + sorted(k for k in pred if k.startswith("heads.") and k.endswith(".tracks"))
    flow = ["flow"] + sorted(k for k in pred if k.startswith("heads.") and k.endswith(".flow"))
    return per, track, flow


def window_ranges(n_frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """[start, end) frame ranges of length ``window`` covering n_frames, consecutive ones sharing >= ``overlap`` frames."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if window < 2 or not 1 <= overlap < window:
        raise ValueError(f"need window >= 2 and 1 <= overlap < window, got window={window}, overlap={overlap}")
    if n_frames <= window:
        return [(0, n_frames)]
    step = window - overlap
    out = [(0, window)]
    while out[-1][1] < n_frames:
        # the last window is pulled back to full length (it then overlaps more than asked)
        s = min(out[-1][0] + step, n_frames - window)
        out.append((s, s + window))
    return out


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(scale, R (3, 3), t (3,)) -> 4x4 matrix [[s R, t], [0, 1]] mapping X_k to X_0."""
    M = np.eye(4)
    M[:3, :3] = float(s) * np.asarray(R, dtype=np.float64)
    M[:3, 3] = np.asarray(t, dtype=np.float64)
    return M


def transform_prediction(pred: dict[str, np.ndarray], s: float, R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    """Express a window's predictions (docs/predict.md keys) in another frame: X' = s R X + t -> new dict."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not s > 0:
        raise ValueError(f"need R (3, 3), t (3,), s > 0; got {R.shape}, {t.shape}, {s}")
    out = dict(pred)
    E = np.asarray(pred["extrinsics_w2c"], dtype=np.float64)
    Rc, tc = E[:, :3, :3], E[:, :3, 3]
    E2 = np.zeros_like(E)
    E2[:, :3, :3] = Rc @ R.T
    E2[:, :3, 3] = s * tc - np.einsum("tij,j->ti", Rc @ R.T, t)
    E2[:, 3, 3] = 1.0
    out["extrinsics_w2c"] = E2.astype(np.float32)
    out["depth"] = (pred["depth"] * s).astype(np.float32)
    out["tracks_3d"] = (s * np.asarray(pred["tracks_3d"], dtype=np.float64) @ R.T + t).astype(np.float32)
    out["flow"] = (s * np.asarray(pred["flow"], dtype=np.float64) @ R.T).astype(np.float32)
    return out


def _select(conf_a: np.ndarray, conf_b: np.ndarray, ok: np.ndarray, percentile: float, max_points: int) -> np.ndarray:
    good = ok.copy()
    if good.sum() >= 3:
        good &= (conf_a >= np.percentile(conf_a[ok], percentile)) & (conf_b >= np.percentile(conf_b[ok], percentile))
    idx = np.flatnonzero(good.reshape(-1))
    if idx.size > max_points:  # an even subsample keeps the fit cheap and deterministic
        idx = idx[np.linspace(0, idx.size - 1, max_points).round().astype(np.int64)]
    return idx


def fit_overlap_sim3(
    ref: dict[str, np.ndarray],
    win: dict[str, np.ndarray],
    conf_percentile: float = 30.0,
    max_points: int = 50_000,
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Sim(3) X_ref = s R X_win + t from the same frames' depth (F, H, W), K (F, 3, 3), w2c (F, 4, 4), depth_conf
    in two prediction dicts -> (s, R (3, 3), t (3,), RMS residual in ref units)."""
    for k in ("depth", "intrinsics", "extrinsics_w2c", "depth_conf"):
        if np.shape(ref[k]) != np.shape(win[k]):
            raise ValueError(f"overlap '{k}' differs in shape: {np.shape(ref[k])} vs {np.shape(win[k])}")
    p_ref = world_points(ref["depth"], ref["intrinsics"], ref["extrinsics_w2c"]).astype(np.float64)
    p_win = world_points(win["depth"], win["intrinsics"], win["extrinsics_w2c"]).astype(np.float64)
    ok = (
        np.isfinite(p_ref).all(-1)
        & np.isfinite(p_win).all(-1)
        & (ref["depth"] > 0)
        & (win["depth"] > 0)
        & np.isfinite(ref["depth_conf"])
        & np.isfinite(win["depth_conf"])
    )
    idx = _select(ref["depth_conf"], win["depth_conf"], ok, conf_percentile, max_points)
    if idx.size < 3:
        raise ValueError(f"window alignment needs >= 3 valid overlapping points, found {idx.size}")
    src, dst = p_win.reshape(-1, 3)[idx], p_ref.reshape(-1, 3)[idx]
    R_t, t_t, s = umeyama(torch.from_numpy(src), torch.from_numpy(dst), with_scale=True)
    R, t = R_t.numpy(), t_t.numpy()
    resid = float(np.sqrt(np.mean(np.sum((s * src @ R.T + t - dst) ** 2, axis=-1))))
    return float(s), R, t, resid


class _TensorFrames:
    """A (T, 3, H, W) tensor as a frame source: ``len`` and ``read(a, b)``."""

    def __init__(self, frames: torch.Tensor) -> None:
        if frames.ndim != 4 or frames.shape[1] != 3:
            raise ValueError(f"frames must be (T, 3, H, W), got shape {tuple(frames.shape)}")
        self.frames = frames

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def read(self, a: int, b: int) -> torch.Tensor:
        return self.frames[a:b]


class WindowStream:
    """Predict overlapping windows of a frame source one by one -> chunks of final frames in window 0's frame.

    ``for chunk in WindowStream(predictor, frames, window, overlap): ...``: each chunk is a dict
    with ``start`` (its first frame) and, for its n frames, every per-frame, track and flow key
    of docs/predict.md (``motion_mask`` and ``flow_pairs`` included) plus other heads' outputs.
    After the first chunk, ``static`` holds the keys that do not depend on the frame
    (``track_queries``, ``image_size``, ...); when the iteration ends, ``ranges`` and ``sims``
    ((NW, 4, 4) Sim(3) of each window) are complete. ``frames`` is a (T, 3, H, W) tensor or
    anything with ``len`` and ``read(a, b)``; ``intrinsics`` K (3, 3) in pixels of the frames
    replaces the predicted ones in every window.
    """

    def __init__(
        self,
        predictor: Any,
        frames: Any,
        window: int,
        overlap: int,
        progress: Callable[[str, int, int], None] | None = None,
        intrinsics: np.ndarray | None = None,
    ) -> None:
        self.predictor = predictor
        self.source = _TensorFrames(frames) if isinstance(frames, torch.Tensor) else frames
        self.T = len(self.source)
        self.ranges = window_ranges(self.T, window, overlap)
        self.progress = progress
        self.intrinsics = intrinsics
        self.sims: list[np.ndarray] = []
        self.static: dict[str, np.ndarray] = {}
        src = int(predictor.options.track_source)
        if not 0 <= src < self.ranges[0][1]:
            raise ValueError(f"track_source {src} must lie in the first window [0, {self.ranges[0][1]})")
        self.track_source = src

    def _stage(self, k: int) -> Callable[[str, int, int], None] | None:
        progress, n = self.progress, len(self.ranges)
        if progress is None or n == 1:
            return progress
        return lambda name, done, total: progress(f"window {k + 1}/{n} {name}", done, total)

    def _predict(self, k: int, frames: torch.Tensor, **kw: Any) -> dict[str, np.ndarray]:
        if self.intrinsics is not None:  # only then: a stand-in predictor need not take the keyword
            kw["intrinsics"] = self.intrinsics
        return self.predictor.predict(frames, progress=self._stage(k), **kw)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        opt = self.predictor.options
        T, ranges = self.T, self.ranges
        if len(ranges) == 1:
            pred = self._predict(0, self.source.read(0, T), track_source=self.track_source)
            per, track, flow = _frame_keys(pred)
            self.static = {k: pred[k] for k in STATIC_KEYS if k in pred}
            self.sims = [np.eye(4)]
            yield {"start": 0, **{k: pred[k] for k in (*per, *track, *flow, "motion_mask", "flow_pairs")}}
            return
        # frame j -> its final values (held until its flow is known), and the overlap cache for the next fit
        frame_data: dict[int, dict[str, np.ndarray]] = {}
        flow_data: dict[int, dict[str, np.ndarray]] = {}
        cache: dict[int, dict[str, np.ndarray]] = {}
        next_emit = 0
        for k, (a, b) in enumerate(ranges):
            if k == 0:
                pred = self._predict(0, self.source.read(a, b), track_source=self.track_source)
                sim = (1.0, np.eye(3), np.zeros(3))
                self.static = {key: pred[key] for key in STATIC_KEYS if key in pred}
            else:
                prev_end = ranges[k - 1][1]
                handoff = prev_end - 1  # last frame the merged result already holds
                pred = self._predict(
                    k,
                    self.source.read(a, b),
                    track_points=cache[handoff]["tracks_2d"],
                    track_source=handoff - a,
                )
                ref = {key: np.stack([cache[j][key] for j in range(a, prev_end)]) for key in _FIT}
                winv = {key: pred[key][: prev_end - a] for key in _FIT}
                s, R, t, _ = fit_overlap_sim3(ref, winv, float(opt.conf_percentile))
                pred = transform_prediction(pred, s, R, t)
                sim = (s, R, t)
                # a track hidden at the hand-off was re-seeded from a guessed position
                pred["track_visibility"] = pred["track_visibility"] & cache[handoff]["track_visibility"][None]
            self.sims.append(sim3_matrix(*sim))
            per, track, flow = _frame_keys(pred)
            for j in range(a, b):
                if j not in frame_data and j >= next_emit and j not in cache:
                    frame_data[j] = {key: pred[key][j - a] for key in (*per, *track)}
                    cache[j] = {key: pred[key][j - a] for key in (*_FIT, "tracks_2d", "track_visibility")}
            # flow of pair (n, n+1) needs both frames in the window: local frames 0 .. len-2
            for n in range(a, b - 1):
                if n not in flow_data and n >= next_emit:
                    flow_data[n] = {key: pred[key][n - a] for key in flow}
            if k == len(ranges) - 1:
                flow_data[T - 1] = {key: pred[key][-1] for key in flow}  # the closing reverse pair (T-1, T-2)
            ready = []
            while next_emit in frame_data and next_emit in flow_data:
                ready.append(next_emit)
                next_emit += 1
            if ready:
                yield self._chunk(ready, frame_data, flow_data, per + track, flow)
            keep_from = ranges[k + 1][0] if k + 1 < len(ranges) else T
            for j in [j for j in cache if j < keep_from]:
                del cache[j]

    def _chunk(
        self,
        frames: list[int],
        frame_data: dict[int, dict[str, np.ndarray]],
        flow_data: dict[int, dict[str, np.ndarray]],
        keys: list[str],
        flow_keys: list[str],
    ) -> dict[str, Any]:
        """Stack the final values of ``frames`` (consecutive) into one chunk and drop them from the buffers."""
        opt = self.predictor.options
        out: dict[str, Any] = {"start": frames[0]}
        for key in keys:
            out[key] = np.stack([frame_data[j][key] for j in frames])
        for key in flow_keys:
            out[key] = np.stack([flow_data[j][key] for j in frames])
        n = np.asarray(frames)
        T = self.T
        out["flow_pairs"] = np.stack([n, np.where(n < T - 1, n + 1, T - 2)], axis=-1).astype(np.int64)
        out["motion_mask"] = motion_masks_from_flow(
            out["flow"], scale=float(opt.metres_per_unit), threshold=float(opt.motion_threshold_m)
        ).numpy()
        for j in frames:
            del frame_data[j], flow_data[j]
        return out


def predict_windows(
    predictor: Any,
    frames: Any,
    window: int,
    overlap: int,
    progress: Callable[[str, int, int], None] | None = None,
    intrinsics: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Frames (T, 3, H, W) (or a frame source) -> predictions (docs/predict.md keys) of all T frames in window 0's frame.

    ``predictor`` needs ``predict(frames, track_points=None, track_source=None, progress=None)``
    and ``options`` (``track_source``, ``conf_percentile``, ``metres_per_unit``,
    ``motion_threshold_m``). With T <= window this is one ``predict`` call plus the
    ``windows`` / ``window_sim3`` keys. Holds every frame's outputs: for long inputs stream
    ``WindowStream`` into ``uq4r.predict.outputs.PredictionWriter`` instead.
    """
    stream = WindowStream(predictor, frames, window, overlap, progress, intrinsics)
    chunks = list(stream)
    if len(chunks) == 1:
        merged = {k: v for k, v in chunks[0].items() if k != "start"}
    else:
        merged = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0] if k != "start"}
    merged.update(stream.static)
    if "frame_indices" not in merged:
        merged["frame_indices"] = np.arange(stream.T, dtype=np.int64)
    merged["windows"] = np.asarray(stream.ranges, dtype=np.int64)
    merged["window_sim3"] = np.stack(stream.sims)
    return merged
