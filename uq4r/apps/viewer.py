"""``uq4r view DIR``: a viser 3D viewer of a ``uq4r predict`` output folder (optional extra ``viewer``).

Shows the fused static cloud, each frame's dynamic points, every camera as a frustum with
its image, and the 3D tracks up to the current frame; a slider (or "play") moves through
time. Everything is drawn in the frame of camera 0 with OpenCV axes (y down), so the
viewer's up direction is set to -y. The view opens framing the scene: the initial camera
(:func:`initial_view`) looks at the centre of the box around the points and camera centres
from behind and above camera 0, far enough that the box's bounding sphere fits in its field
of view. Install with ``pip install 'uq4r[viewer]'``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uq4r.geometry import matrix_to_quaternion_xyzw
from uq4r.io.export import load_predictions, read_ply
from uq4r.predict.viz import track_colors

__all__ = ["require_viser", "initial_view", "build_scene", "serve", "main"]


def require_viser():
    """Import viser or raise ImportError telling how to install it."""
    try:  # viser is optional (uq4r[viewer])
        import viser
    except ImportError as err:
        raise ImportError(
            "the 3D viewer needs the optional package 'viser': pip install 'uq4r[viewer]' (or pip install viser)"
        ) from err
    return viser


def _rot_to_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> quaternions (N, 4) scalar first (viser's order)."""
    q = matrix_to_quaternion_xyzw(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy()
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1)


def _subsample(n: int, k: int) -> np.ndarray:
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).round().astype(np.int64)


def initial_view(
    points: np.ndarray,
    centres: np.ndarray,
    fov_deg: float = 50.0,
    quantile: float = 0.01,
    margin: float = 1.15,
) -> dict[str, Any]:
    """Points (N, 3) + camera centres (T, 3) in camera 0's frame -> {position, look_at, up, fov (rad), near, far}.

    The box spans the points' ``quantile`` .. ``1 - quantile`` range per axis (stray far
    points do not shrink the scene; 0 keeps every point) and every camera centre. The camera
    looks at its centre along camera 0's optical axis (+z), raised 0.4 towards up (-y), at the
    distance where a sphere ``margin`` x the box's half-diagonal fills the vertical field of view.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    cams = np.asarray(centres, np.float64).reshape(-1, 3)
    pts, cams = pts[np.isfinite(pts).all(-1)], cams[np.isfinite(cams).all(-1)]
    if not 0.0 <= quantile < 0.5:
        raise ValueError(f"quantile must be in [0, 0.5), got {quantile}")
    if pts.shape[0] == 0 and cams.shape[0] == 0:
        raise ValueError("initial_view needs at least one finite point or camera centre")
    parts = [cams] if cams.size else []
    if pts.size:
        parts.append(np.quantile(pts, [quantile, 1.0 - quantile], axis=0) if quantile > 0 else pts)
    both = np.concatenate(parts)
    lo, hi = both.min(0), both.max(0)
    look_at = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2 * margin, 1e-3)
    fov = float(np.deg2rad(fov_deg))
    distance = radius / np.sin(fov / 2)  # the sphere's tangent cone has half-angle fov / 2
    back = np.array([0.0, -0.4, -1.0])  # behind camera 0 (-z) and above it (-y is up in OpenCV axes)
    position = look_at + distance * back / np.linalg.norm(back)
    return {
        "position": position,
        "look_at": look_at,
        "up": np.array([0.0, -1.0, 0.0]),
        "fov": fov,
        "near": max(1e-4, (distance - radius) * 0.05),
        "far": (distance + radius) * 4,
    }


def _read_cloud(path: Path, grey: int) -> tuple[np.ndarray, np.ndarray]:
    """A PLY cloud -> (points (N, 3), colours (N, 3) uint8; ``grey`` where it has none); empty when the file is absent."""
    cloud = read_ply(path) if path.is_file() else {"points": np.zeros((0, 3), np.float32)}
    pts = cloud["points"]
    return pts, cloud.get("colors", np.full_like(pts, grey, dtype=np.uint8))


def _scene_extent(static: np.ndarray, tracks: np.ndarray, centres: np.ndarray) -> float:
    """The scene's size: the median distance of its finite points and camera centres from camera 0 (1 when none)."""
    pts_all = np.concatenate([static, tracks.reshape(-1, 3), centres.astype(np.float32)])
    pts_all = pts_all[np.isfinite(pts_all).all(-1)]
    extent = float(np.median(np.linalg.norm(pts_all, axis=-1))) if pts_all.size else 1.0
    return extent if extent > 0 else 1.0


def _open_framing(server: Any, static: np.ndarray, tracks: np.ndarray, centres: np.ndarray) -> dict[str, Any]:
    """Set the up direction and the initial camera (new clients and "Reset View") to frame the scene -> the view."""
    server.scene.set_up_direction("-y")
    view = initial_view(np.concatenate([static, tracks.reshape(-1, 3)]), centres)
    cam = server.initial_camera  # new clients and "Reset View" open here: the whole scene in frame
    cam.position, cam.look_at, cam.up = tuple(view["position"]), tuple(view["look_at"]), tuple(view["up"])
    cam.fov, cam.near, cam.far = view["fov"], view["near"], view["far"]
    return view


def _track_segments(tr: np.ndarray, vis: np.ndarray, colours: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Tracks (T, Q, 3) up to frame i -> segments (S, 2, 3) between consecutive frames where both ends are visible, colours."""
    if i == 0:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    ok = vis[:i] & vis[1 : i + 1]
    li, qi = np.nonzero(ok)
    return np.stack([tr[li, qi], tr[li + 1, qi]], axis=1), np.repeat(colours[qi][:, None], 2, axis=1)


def _add_controls(server: Any, handles: dict[str, Any], T: int) -> None:
    """The frame slider (shows that frame's dynamic points and tracks) and the play checkbox, into ``handles``."""
    slider = server.gui.add_slider("frame", min=0, max=max(T - 1, 0), step=1, initial_value=0, disabled=T == 1)
    playing = server.gui.add_checkbox("play", initial_value=False)

    def show(i: int) -> None:
        for j in range(T):
            handles["dynamic"][j].visible = j == i
            handles["tracks"][j].visible = j == i

    @slider.on_update
    def _(_event: Any) -> None:
        show(int(slider.value))

    handles["slider"], handles["play"], handles["show"] = slider, playing, show


def build_scene(
    server: Any, out_dir: str | Path, max_points: int = 300_000, point_size: float | None = None
) -> dict[str, Any]:
    """Populate a viser server from a predict folder -> handles {"static", "dynamic": [T], "cameras": [T], "tracks": [T], "slider"}."""
    out_dir = Path(out_dir)
    pred = load_predictions(out_dir)
    E = pred["extrinsics_w2c"].astype(np.float64)
    K = pred["intrinsics"].astype(np.float64)
    T, H, W = pred["depth"].shape
    R, t = E[:, :3, :3], E[:, :3, 3]
    centres = -np.einsum("tji,tj->ti", R, t)
    sp, colours = _read_cloud(out_dir / "points" / "static_fused.ply", 200)
    keep = _subsample(sp.shape[0], max_points)
    extent = _scene_extent(sp, pred["tracks_3d"], centres)
    ps = point_size if point_size is not None else 0.004 * extent
    view = _open_framing(server, sp, pred["tracks_3d"], centres)
    handles: dict[str, Any] = {"extent": extent, "view": view}
    handles["static"] = server.scene.add_point_cloud("/static", sp[keep], colours[keep], point_size=ps)
    handles["dynamic"], handles["cameras"], handles["tracks"] = [], [], []
    fov_v = 2 * np.arctan2(H / 2.0, K[:, 1, 1])
    wxyz = _rot_to_wxyz(np.transpose(R, (0, 2, 1)))
    thumbs = pred["images"][:, :: max(1, H // 96), :: max(1, W // 96)]
    tr = pred["tracks_3d"].astype(np.float32)  # (T, Q, 3)
    tcol = track_colors(tr.shape[1])
    per_frame = max(1, max_points // max(T, 1))
    for i in range(T):  # one scene node per frame; the per-point work is vectorized inside
        dp, dc = _read_cloud(out_dir / "points" / f"dynamic_{i:04d}.ply", 255)
        dk = _subsample(dp.shape[0], per_frame)
        handles["dynamic"].append(
            server.scene.add_point_cloud(f"/frames/{i:04d}/dynamic", dp[dk], dc[dk], point_size=ps, visible=i == 0)
        )
        handles["cameras"].append(
            server.scene.add_camera_frustum(
                f"/cameras/{i:04d}",
                fov=float(fov_v[i]),
                aspect=W / H,
                scale=0.08 * extent,
                image=thumbs[i],
                wxyz=wxyz[i],
                position=centres[i],
                color=(255, 120, 0) if i == 0 else (60, 60, 60),
            )
        )
        segs, cols = _track_segments(tr, pred["track_visibility"], tcol, i)
        handles["tracks"].append(
            server.scene.add_line_segments(
                f"/frames/{i:04d}/tracks", segs, cols, thickness=0.002 * extent, visible=i == 0
            )
        )
    _add_controls(server, handles, T)
    return handles


def serve(
    out_dir: str | Path, host: str = "0.0.0.0", port: int = 8080, max_points: int = 300_000, verbose: bool = True
) -> tuple[Any, dict[str, Any]]:
    """Start a viser server on host:port showing ``out_dir`` -> (server, handles); call ``server.stop()`` to end it."""
    viser = require_viser()
    server = viser.ViserServer(host=host, port=port, verbose=verbose)
    try:
        handles = build_scene(server, out_dir, max_points=max_points)
    except BaseException:
        server.stop()
        raise
    return server, handles


def main(argv: Sequence[str] | None = None) -> int:
    """``uq4r view DIR [--host H] [--port P] [--max-points N]``: serve until Ctrl-C; returns the exit code."""
    p = argparse.ArgumentParser(
        prog="uq4r view",
        description="3D viewer (viser) of a `uq4r predict` output folder: static cloud, per-frame dynamic points, "
        "cameras with their images, 3D tracks; opens framing the scene. Needs pip install 'uq4r[viewer]'.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("dir", help="folder written by `uq4r predict` (holds predictions.npz)")
    p.add_argument("--host", default="0.0.0.0", help="address to listen on (127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port of the viewer's web page")
    p.add_argument(
        "--max-points", type=int, default=300_000, help="points drawn at most: static cloud, and over all frames"
    )
    p.add_argument("--fps", type=float, default=5.0, help="playback speed of the 'play' checkbox")
    a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        require_viser()
        if not (Path(a.dir) / "predictions.npz").is_file():
            raise FileNotFoundError(f"{a.dir} has no predictions.npz: not a `uq4r predict` output folder")
        server, h = serve(a.dir, a.host, a.port, a.max_points)
    except (ImportError, OSError, ValueError, KeyError) as err:
        print(f"uq4r view: error: {err}", file=sys.stderr)
        return 1
    print(f"uq4r view: serving {a.dir} at http://{a.host}:{a.port} (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(1.0 / a.fps)
            if h["play"].value and h["slider"].max > 0:
                h["slider"].value = (int(h["slider"].value) + 1) % (int(h["slider"].max) + 1)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
