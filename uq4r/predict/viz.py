"""Pictures of predictions: depth colour maps, 2D tracks over frames, motion-mask overlays,
a top-down camera trajectory plot, an overview montage and MP4 writing.

Images are numpy ``uint8`` RGB ``(H, W, 3)``; pixel coordinates follow OpenCV (centre of
pixel (row i, col j) at x = j, y = i). Plots use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "track_colors",
    "colorize_depth",
    "draw_tracks",
    "overlay_mask",
    "plot_trajectory_topdown",
    "overview",
    "write_png",
    "write_video",
]


def _check_image(img: np.ndarray, name: str = "image") -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"{name} must be an (H, W, 3) uint8 RGB image, got shape {a.shape} dtype {a.dtype}")
    return a


def _cmap(name: str):
    import matplotlib

    return matplotlib.colormaps[name]


def track_colors(n: int, cmap: str = "hsv") -> np.ndarray:
    """n distinct track colours -> (n, 3) uint8, spread along a colour map (stable for a given n)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    # a golden-ratio walk keeps neighbours in a grid far apart in hue
    pos = (np.arange(n) * 0.618033988749895) % 1.0
    return (np.asarray(_cmap(cmap)(pos))[:, :3] * 255).round().astype(np.uint8)


def colorize_depth(
    depth: np.ndarray,
    valid: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "turbo",
) -> np.ndarray:
    """Depth (H, W) -> colour map (H, W, 3) uint8 of inverse depth (near = warm); invalid pixels black.

    The range defaults to the 2nd / 98th percentiles of valid inverse depth so a few outliers
    do not wash the picture out; pass ``vmin``/``vmax`` (in depth units) to share a range.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != d.shape:
            raise ValueError(f"valid must have the depth's shape {d.shape}, got {v.shape}")
        ok &= v
    out = np.zeros((*d.shape, 3), dtype=np.uint8)
    if not ok.any():
        return out
    inv = np.zeros_like(d)
    inv[ok] = 1.0 / d[ok]
    lo = 1.0 / vmax if vmax else float(np.percentile(inv[ok], 2))
    hi = 1.0 / vmin if vmin else float(np.percentile(inv[ok], 98))
    x = np.clip((inv - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = (np.asarray(_cmap(cmap)(x))[..., :3] * 255).round().astype(np.uint8)
    out[ok] = rgb[ok]
    return out


def draw_tracks(
    frame: np.ndarray,
    tracks_2d: np.ndarray,
    visibility: np.ndarray,
    t: int,
    colors: np.ndarray | None = None,
    tail: int = 10,
    radius: int = 2,
) -> np.ndarray:
    """Draw frame t of tracks (T, Q, 2) pixels with visibility (T, Q) on frame (H, W, 3) -> new image.

    Visible points are filled dots, occluded ones rings; a tail joins the last ``tail``
    positions (segments whose ends are both visible). Drawing is vectorized numpy
    scattering (no per-track loop), without anti-aliasing.
    """
    img = _check_image(frame, "frame").copy()
    tr = np.asarray(tracks_2d, dtype=np.float64)
    vis = np.asarray(visibility, dtype=bool)
    if tr.ndim != 3 or tr.shape[2] != 2:
        raise ValueError(f"tracks_2d must be (T, Q, 2), got shape {tr.shape}")
    if vis.shape != tr.shape[:2]:
        raise ValueError(f"visibility must be (T, Q) = {tr.shape[:2]}, got {vis.shape}")
    T, Q = vis.shape
    if not 0 <= t < T:
        raise ValueError(f"t must lie in [0, {T}), got {t}")
    cols = track_colors(Q) if colors is None else np.asarray(colors, dtype=np.uint8)
    if cols.shape != (Q, 3):
        raise ValueError(f"colors must be (Q, 3) = ({Q}, 3), got {cols.shape}")
    H, W = img.shape[:2]
    pos = np.nan_to_num(tr, nan=-1e6, posinf=-1e6, neginf=-1e6).clip(-1e6, 1e6)
    t0 = max(0, t - tail)
    if t > t0:
        # tails: sample every segment densely (about 2 samples per pixel of length) and scatter
        a, b = pos[t0:t], pos[t0 + 1 : t + 1]  # (L, Q, 2)
        ok = vis[t0:t] & vis[t0 + 1 : t + 1]
        length = np.where(ok, np.linalg.norm(b - a, axis=-1), 0.0)
        n = int(min(np.ceil(2 * length.max()) + 1, 4 * max(H, W))) if ok.any() else 1
        w = np.linspace(0.0, 1.0, max(n, 2))[:, None, None, None]
        pts = a[None] * (1 - w) + b[None] * w  # (n, L, Q, 2)
        sel = np.broadcast_to(ok[None], pts.shape[:3])
        qi = np.broadcast_to(np.arange(Q)[None, None], pts.shape[:3])[sel]
        _scatter(img, pts[sel], cols[qi])
    # dots: a filled disk when visible, a ring when occluded
    oy, ox = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    r2 = ox**2 + oy**2
    disk = r2 <= radius * radius + radius
    ring = disk & (r2 >= (radius - 1) ** 2 + (radius - 1))
    offs = np.stack([ox, oy], axis=-1)  # (k, k, 2)
    keep = np.where(vis[t][:, None, None], disk[None], ring[None])  # (Q, k, k)
    centres = np.rint(pos[t])[:, None, None, :] + offs[None]  # (Q, k, k, 2)
    qi = np.broadcast_to(np.arange(Q)[:, None, None], keep.shape)[keep]
    _scatter(img, centres[keep], cols[qi])
    return img


def _scatter(img: np.ndarray, xy: np.ndarray, colours: np.ndarray) -> None:
    """Set pixels nearest to xy (N, 2) to colours (N, 3) in place, dropping those outside the image."""
    ij = np.rint(xy).astype(np.int64)
    H, W = img.shape[:2]
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    img[ij[inside, 1], ij[inside, 0]] = colours[inside]


def overlay_mask(
    frame: np.ndarray, mask: np.ndarray, color: tuple[int, int, int] = (255, 40, 40), alpha: float = 0.55
) -> np.ndarray:
    """Blend ``color`` over frame (H, W, 3) where mask (h, w) is true (resized nearest to H x W) -> new image."""
    img = _check_image(frame, "frame")
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be (h, w), got shape {m.shape}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    if m.shape != img.shape[:2]:
        m = cv2.resize(m.astype(np.uint8), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST).astype(bool)
    out = img.astype(np.float32)
    out[m] = (1 - alpha) * out[m] + alpha * np.asarray(color, dtype=np.float32)
    return out.round().astype(np.uint8)


def plot_trajectory_topdown(
    extrinsics_w2c: np.ndarray, path: str | os.PathLike | None = None, title: str = "camera trajectory (top-down, x-z)"
) -> np.ndarray:
    """Top-down (x right, z up the page) plot of camera centres and viewing directions from w2c (T, 4, 4) -> RGB image.

    World = camera of frame 0 (OpenCV: y points down, so looking along -y shows the x-z
    ground plane). Written to ``path`` as PNG when given.
    """
    E = np.asarray(extrinsics_w2c, dtype=np.float64)
    if E.ndim != 3 or E.shape[1:] != (4, 4):
        raise ValueError(f"extrinsics_w2c must be (T, 4, 4), got shape {E.shape}")
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    R, t = E[:, :3, :3], E[:, :3, 3]
    centres = -np.einsum("tji,tj->ti", R, t)  # C = -R^T t
    forward = R[:, 2, :]  # camera z axis in world = third row of R
    span = max(float(np.ptp(centres[:, [0, 2]], axis=0).max()), 1e-3)
    fig = Figure(figsize=(5, 5), dpi=100)
    canvas = FigureCanvasAgg(fig)  # attaches itself as fig.canvas
    ax = fig.add_subplot(1, 1, 1)
    T = E.shape[0]
    colours = _cmap("viridis")(np.linspace(0, 1, max(T, 2)))[:T]
    ax.plot(centres[:, 0], centres[:, 2], "-", color="0.6", lw=1)
    ax.quiver(
        centres[:, 0],
        centres[:, 2],
        forward[:, 0],
        forward[:, 2],
        color=colours,
        angles="xy",
        scale_units="xy",
        scale=1.0 / (0.15 * span),
        width=0.004,
    )
    ax.scatter(centres[:, 0], centres[:, 2], c=colours, s=18, zorder=3)
    ax.scatter(centres[:1, 0], centres[:1, 2], marker="*", s=120, c="k", zorder=4, label="frame 0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (model units)")
    ax.set_ylabel("z (model units)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    if path is not None:
        write_png(path, img)
    return img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def overview(panels: list[tuple[str, np.ndarray]], columns: int = 2) -> np.ndarray:
    """Labelled montage of same-size RGB panels [(label, (H, W, 3) uint8), ...] -> (rows*H, columns*W, 3)."""
    if not panels:
        raise ValueError("overview needs at least one panel")
    H, W = _check_image(panels[0][1], f"panel '{panels[0][0]}'").shape[:2]
    tiles = []
    for name, img in panels:
        img = _check_image(img, f"panel '{name}'")
        if img.shape[:2] != (H, W):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        tiles.append(_label(img, name))
    while len(tiles) % columns:
        tiles.append(np.zeros((H, W, 3), np.uint8))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an RGB uint8 image (H, W, 3) as PNG; raises OSError when OpenCV cannot write it."""
    img = _check_image(image)
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write PNG {path}")
    return path


def write_video(path: str | os.PathLike, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    """Write RGB uint8 frames [(H, W, 3), ...] as MP4 (OpenCV 'mp4v'); raises OSError when no writer opens."""
    if not frames:
        raise ValueError("write_video needs at least one frame")
    H, W = _check_image(frames[0], "frames[0]").shape[:2]
    path = Path(path)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), float(fps), (W, H))
    if not writer.isOpened():
        raise OSError(f"OpenCV could not open an MP4 writer for {path}")
    try:
        for i, f in enumerate(frames):
            f = _check_image(f, f"frames[{i}]")
            if f.shape[:2] != (H, W):
                raise ValueError(f"frames[{i}] is {f.shape[:2]}, the video is {(H, W)}")
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
