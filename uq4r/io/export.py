"""Prediction exports: ``predictions.npz`` (documented keys, see docs/predict.md) and PLY point clouds.

PLY files are binary little-endian with ``float x, y, z`` and ``uchar red, green, blue``
vertex properties (what MeshLab, CloudCompare, Open3D and trimesh read); an optional
``float confidence`` property rides along. ``read_ply`` reads back exactly what
``write_ply`` writes (and ASCII/binary PLYs with the same vertex layout) with numpy only.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "NPZ_KEYS",
    "write_ply",
    "read_ply",
    "save_predictions",
    "load_predictions",
    "check_predictions",
    "world_points",
]

# key -> (shape spec, dtype kind, meaning). Shape letters: T frames, H x W image, Q tracks,
# Hf x Wf flow grid. Kept here so the writer, the reader check, the docs and the tests agree.
NPZ_KEYS: dict[str, tuple[tuple[str | int, ...], str, str]] = {
    "images": (("T", "H", "W", 3), "u", "input frames after resizing, RGB uint8"),
    "frame_indices": (("T",), "i", "index of each frame in the input video / sorted folder"),
    "image_size": ((2,), "i", "(H, W) of the resized frames every other key refers to"),
    "original_size": ((2,), "i", "(H, W) of the input frames before resizing"),
    "extrinsics_w2c": (("T", 4, 4), "f", "world-to-camera, OpenCV axes, world = camera of frame 0"),
    "intrinsics": (("T", 3, 3), "f", "OpenCV K in pixels of the resized frames"),
    "depth": (("T", "H", "W"), "f", "z in each frame's camera, model units"),
    "depth_conf": (("T", "H", "W"), "f", "depth confidence 1 + exp(logit) (>= 1, higher is surer)"),
    "tracks_3d": (("T", "Q", 3), "f", "3D position at frame t of each tracked point, world frame"),
    "tracks_2d": (("T", "Q", 2), "f", "pixel (x, y) of each tracked point in frame t"),
    "track_visibility": (("T", "Q"), "b", "visible in frame t (visibility probability > 0.5)"),
    "track_vis_prob": (("T", "Q"), "f", "sigmoid of the visibility logit"),
    "track_conf": (("T", "Q"), "f", "3D point confidence 1 + exp(logit)"),
    "track_queries": (("Q", 2), "f", "pixel (x, y) of each track in its source frame"),
    "track_source": ((), "i", "source frame index of the tracks"),
    "flow": (("T", "Hf", "Wf", 3), "f", "scene flow P(t) - P(s) of pair flow_pairs[n], world frame"),
    "flow_pairs": (("T", 2), "i", "(s, t) of each flow map: (n, n+1), last (T-1, T-2)"),
    "flow_stride": ((), "i", "pixel stride of the flow / motion-mask grid"),
    "motion_mask": (("T", "Hf", "Wf"), "b", "dynamic pixel: metres_per_unit * |flow| > motion_threshold_m"),
    "metres_per_unit": ((), "f", "assumed metres per model unit used for the motion threshold"),
    "motion_threshold_m": ((), "f", "motion threshold in metres (paper: 0.02)"),
    "windows": (("NW", 2), "i", "[start, end) frame range of each prediction window"),
    "window_sim3": (("NW", 4, 4), "f", "s*R | t mapping each window's frame into frame 0's"),
}


def _check_points(points: np.ndarray, colors: np.ndarray | None, confidence: np.ndarray | None) -> tuple:
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    c = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != p.shape:
            raise ValueError(f"colors must be (N, 3) like points {p.shape}, got shape {c.shape}")
        if c.dtype != np.uint8:
            # float colours are taken as [0, 1]
            c = np.clip(np.rint(np.asarray(c, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    w = None
    if confidence is not None:
        w = np.asarray(confidence, dtype=np.float32).reshape(-1)
        if w.shape[0] != p.shape[0]:
            raise ValueError(f"confidence must have {p.shape[0]} values (one per point), got {w.shape[0]}")
    return p, c, w


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
) -> Path:
    """Write points (N, 3) with optional colours (N, 3) uint8 (or float in [0,1]) and confidence (N,) as binary PLY."""
    p, c, w = _check_points(points, colors, confidence)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if c is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if w is not None:
        fields += [("confidence", "<f4")]
    rec = np.empty(p.shape[0], dtype=np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    if c is not None:
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if w is not None:
        rec["confidence"] = w
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by uq4r", f"element vertex {p.shape[0]}"]
    header += [f"property {ply_type[t]} {n}" for n, t in fields]
    header += ["end_header"]
    path = Path(path)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())
    return path


_PLY_DTYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a vertex-only PLY -> {"points": (N, 3) float32, "colors": (N, 3) uint8 if present, other properties (N,)}."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PLY file not found: {path}")
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file (no 'ply' magic or no end_header)")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props, in_vertex = None, None, [], False
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                count = int(tok[2])
            elif count is not None:
                break  # only a leading vertex element is supported; later elements are ignored
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise ValueError(f"{path}: list properties in the vertex element are not supported")
            if tok[1] not in _PLY_DTYPES:
                raise ValueError(f"{path}: unknown PLY property type '{tok[1]}'")
            props.append((tok[2], _PLY_DTYPES[tok[1]]))
    if count is None or fmt is None:
        raise ValueError(f"{path}: PLY header has no format line or no vertex element")
    names = [n for n, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"{path}: vertex element lacks x/y/z properties (has {names})")
    if fmt == "ascii":
        text = data[body_start:].decode("ascii").split()
        need = count * len(props)
        if len(text) < need:
            raise ValueError(f"{path}: truncated ASCII PLY ({len(text)} values, {need} expected)")
        arr = np.array(text[:need], dtype=np.float64).reshape(count, len(props))
        rec = {n: arr[:, i].astype(t) for i, (n, t) in enumerate(props)}
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(n, order + t) for n, t in props])
        need = count * dt.itemsize
        if len(data) - body_start < need:
            raise ValueError(f"{path}: truncated PLY ({len(data) - body_start} bytes of vertex data, {need} expected)")
        raw = np.frombuffer(data, dtype=dt, count=count, offset=body_start)
        rec = {n: raw[n].astype(np.dtype(t).newbyteorder("=")) for n, t in props}
    else:
        raise ValueError(f"{path}: unknown PLY format '{fmt}'")
    out = {"points": np.stack([rec["x"], rec["y"], rec["z"]], axis=-1).astype(np.float32)}
    if {"red", "green", "blue"} <= set(names):
        out["colors"] = np.stack([rec["red"], rec["green"], rec["blue"]], axis=-1).astype(np.uint8)
    for n in names:
        if n not in ("x", "y", "z", "red", "green", "blue"):
            out[n] = rec[n]
    return out


def check_predictions(pred: Mapping[str, Any]) -> None:
    """Check a predictions mapping against NPZ_KEYS (required keys present, shapes consistent); raises ValueError/KeyError."""
    required = [k for k in NPZ_KEYS if k not in ("windows", "window_sim3")]
    missing = [k for k in required if k not in pred]
    if missing:
        raise KeyError(f"predictions lack required key(s) {missing}")
    # heads.<key>.* / dense.<key>: outputs of plugin heads, written as their head declares them
    unknown = sorted(k for k in set(pred) - set(NPZ_KEYS) if not k.startswith(("heads.", "dense.")))
    if unknown:
        raise KeyError(f"predictions have undocumented key(s) {unknown}; documented: {list(NPZ_KEYS)}")
    dims: dict[str, int] = {}
    for key, (spec, kind, _) in NPZ_KEYS.items():
        if key not in pred:
            continue
        a = np.asarray(pred[key])
        if a.ndim != len(spec):
            raise ValueError(f"predictions['{key}'] must have shape {spec}, got {a.shape}")
        for d, n in zip(spec, a.shape):
            if isinstance(d, int):
                if n != d:
                    raise ValueError(f"predictions['{key}'] must have shape {spec}, got {a.shape}")
            elif dims.setdefault(d, n) != n:
                raise ValueError(f"predictions['{key}'] has {d}={n} but an earlier key has {d}={dims[d]}")
        ok = {"f": a.dtype.kind == "f", "i": a.dtype.kind in "iu", "u": a.dtype == np.uint8, "b": a.dtype == np.bool_}[
            kind
        ]
        if not ok:
            raise ValueError(f"predictions['{key}'] has dtype {a.dtype}, expected kind '{kind}'")
    if tuple(int(x) for x in np.asarray(pred["image_size"])) != (dims["H"], dims["W"]):
        raise ValueError(
            f"image_size {np.asarray(pred['image_size']).tolist()} does not match the maps' (H, W) = {(dims['H'], dims['W'])}"
        )


def save_predictions(path: str | os.PathLike, pred: Mapping[str, Any]) -> Path:
    """Check then write a predictions mapping (documented keys only) to an uncompressed .npz file."""
    check_predictions(pred)
    path = Path(path)
    # numpy's stub lets **kwds match savez's keyword allow_pickle: bool; keys here are documented array names
    np.savez(path, **{k: np.asarray(v) for k, v in pred.items()})  # type: ignore[arg-type]
    return path


def load_predictions(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read ``predictions.npz`` (a file or the folder holding it) -> dict of arrays, checked against NPZ_KEYS."""
    path = Path(path)
    if path.is_dir():
        path = path / "predictions.npz"
    if not path.is_file():
        raise FileNotFoundError(f"predictions file not found: {path}")
    with np.load(path, allow_pickle=False) as z:
        pred = {k: z[k] for k in z.files}
    check_predictions(pred)
    return pred


def world_points(depth: np.ndarray, intrinsics: np.ndarray, extrinsics_w2c: np.ndarray) -> np.ndarray:
    """Depth (T, H, W), K (T, 3, 3), world-to-camera (T, 4, 4) -> world (frame-0) points (T, H, W, 3)."""
    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(intrinsics, dtype=np.float64)
    E = np.asarray(extrinsics_w2c, dtype=np.float64)
    if depth.ndim != 3 or K.shape != (depth.shape[0], 3, 3) or E.shape != (depth.shape[0], 4, 4):
        raise ValueError(f"need depth (T,H,W), K (T,3,3), w2c (T,4,4); got {depth.shape}, {K.shape}, {E.shape}")
    T, H, W = depth.shape
    gy, gx = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    x = (gx[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None] * depth
    y = (gy[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None] * depth
    cam = np.stack([x, y, depth], axis=-1)  # (T, H, W, 3)
    R, t = E[:, :3, :3], E[:, :3, 3]
    # camera -> world is the inverse rigid transform: X_w = R^T (X_c - t)
    world = np.einsum("tji,thwj->thwi", R, cam - t[:, None, None, :])
    return world.astype(np.float32)
