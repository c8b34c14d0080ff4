"""Write generator clips in the on-disk formats our readers read (tests, demos, conformance).

``synthetic_raw_clip`` renders a procedural clip as a :class:`RawClip` with dense tracks; the
``export_*`` functions write it as PointOdyssey, TAPVid-3D, CoTracker3-Kubric, Dynamic Replica,
Sintel or plain-folder data. Each format registers a tiny-clip writer with
``uq4r.data.formats.resolve_root``, which lets a reader's ``root`` be the string ``"synthetic"``
(this is how registered readers get a smallest test config without any downloaded data).
"""

from __future__ import annotations

import functools
import gzip
import json
import struct
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import P3D_FLIP, SINTEL_TAG, register_synthetic_writer
from uq4r.data.sampler import RawClip
from uq4r.data.synthetic import SyntheticScene
from uq4r.geometry import invert_extrinsics, transform_points

__all__ = [
    "synthetic_raw_clip",
    "write_png",
    "export_pointodyssey",
    "export_tapvid3d",
    "export_kubric",
    "export_dynamic_replica",
    "export_sintel",
    "export_folder",
    "export_vkitti2",
    "export_hypersim",
]


def synthetic_raw_clip(
    seed: int = 0, num_views: int = 4, height: int = 32, width: int = 40, num_tracks: int = 64
) -> RawClip:
    """A procedural clip with depth and ``num_tracks`` dense 3-D tracks (world = view 0)."""
    scene = SyntheticScene(seed, num_views, height, width)
    c = scene.render()
    tr = scene.tracks(num_tracks)
    return RawClip(
        images=c.images,
        intrinsics=c.intrinsics,
        extrinsics=c.extrinsics,
        depth=c.depth,
        depth_valid=c.depth_valid,
        tracks_3d=tr["trajs_3d"],
        tracks_2d=tr["trajs_2d"],
        track_visible=tr["visibs"],
        track_valid=tr["valids"],
        name=f"synthetic_{seed:05d}",
    )


def _u8(img: Tensor) -> np.ndarray:
    """(3,H,W) [0,1] -> (H,W,3) uint8 BGR for OpenCV."""
    a = (img.clamp(0, 1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
    return cv2.cvtColor(a, cv2.COLOR_RGB2BGR)


def write_png(path: Path, img: Tensor) -> None:
    """Write one RGB image (3,H,W) in [0,1] losslessly (8 bit)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), _u8(img)):
        raise OSError(f"cannot write {path}")


def _tracks_3d(clip: RawClip) -> Tensor:
    if clip.tracks_3d is None:
        raise ValueError(f"{clip.name}: exporting this format needs tracks")
    return clip.tracks_3d


def _tracks_np(clip: RawClip) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t3 = _tracks_3d(clip)
    if clip.tracks_2d is None:
        raise ValueError(f"{clip.name}: exporting this format needs 2-D tracks")
    # RawClip.__post_init__ fills track_visible / track_valid whenever tracks_3d is set
    assert clip.track_visible is not None and clip.track_valid is not None
    return (
        t3.numpy().astype(np.float32),
        clip.tracks_2d.numpy().astype(np.float32),
        clip.track_visible.numpy(),
        clip.track_valid.numpy(),
    )


def _depth(clip: RawClip) -> Tensor:
    if clip.depth is None:
        raise ValueError(f"{clip.name}: exporting this format needs depth")
    return clip.depth


def export_pointodyssey(clip: RawClip, root: str | Path, split: str = "train") -> Path:
    """PointOdyssey v1.2 layout: <root>/<split>/<name>/{rgbs/rgb_%05d.jpg, depths/depth_%05d.png, anno.npz, info.npz}.

    As y-zheng18/point_odyssey utils/gen_tracking_indoor.py writes it: depth clipped to [0, 1000] m
    and floored to uint16 (65535 = 1000 m or farther), ``np.savez`` (uncompressed) annotations;
    ``info.npz`` holds the annotations' shape as aharley/pips2 datasets/pointodysseydataset_3d.py reads it.
    """
    seq = Path(root) / split / clip.name
    t3, t2, vis, val = _tracks_np(clip)
    (seq / "depths").mkdir(parents=True, exist_ok=True)
    (seq / "rgbs").mkdir(parents=True, exist_ok=True)
    for i in range(clip.num_frames):
        rgb = seq / "rgbs" / f"rgb_{i:05d}.jpg"
        if not cv2.imwrite(str(rgb), _u8(clip.images[i]), [cv2.IMWRITE_JPEG_QUALITY, 100]):
            raise OSError(f"cannot write {rgb}")
        d16 = (np.clip(_depth(clip)[i].numpy().astype(np.float64), 0.0, 1000.0) * 65535.0 / 1000.0).astype(np.uint16)
        cv2.imwrite(str(seq / "depths" / f"depth_{i:05d}.png"), d16)
    np.savez(
        seq / "anno.npz",
        trajs_2d=t2,
        trajs_3d=t3,
        valids=val,
        visibs=vis,
        intrinsics=clip.intrinsics.numpy(),
        extrinsics=clip.extrinsics.numpy(),
    )
    np.savez(seq / "info.npz", trajs_3d=np.array(t3.shape, dtype=np.int64))
    return seq


def export_tapvid3d(clip: RawClip, root: str | Path, with_depth: bool = True, jpeg_quality: int = 100) -> Path:
    """TAPVid-3D npz (WorldTrack variant with depth_map and extrinsics_w2c): <root>/<name>.npz.

    As tapnet ``tapnet/tapvid3d/annotation_generation/adt_utils.py`` writes it: ``images_jpeg_bytes``
    is a list of JPEG byte strings, which ``np.savez`` stores as a bytes array (no pickle).
    """
    t3, t2, vis, val = _tracks_np(clip)
    cam = transform_points(clip.extrinsics, _tracks_3d(clip)).numpy()  # (T,N,3) each frame's camera
    jpgs = []
    for i in range(clip.num_frames):
        ok, buf = cv2.imencode(".jpg", _u8(clip.images[i]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise OSError(f"{clip.name}: cannot encode frame {i} as JPEG")
        jpgs.append(buf.tobytes())
    first = np.argmax(vis, axis=0)  # query at the first visible frame
    n = np.arange(t2.shape[1])
    K = clip.intrinsics[0]
    extra = {"depth_map": _depth(clip).numpy().astype(np.float32)} if with_depth else {}
    path = Path(root) / f"{clip.name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        images_jpeg_bytes=jpgs,
        tracks_XYZ=cam.astype(np.float32),
        visibility=vis,
        queries_xyt=np.stack([t2[first, n, 0], t2[first, n, 1], first.astype(np.float32)], -1).astype(np.float32),
        fx_fy_cx_cy=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=np.float32),
        extrinsics_w2c=clip.extrinsics.numpy().astype(np.float32),
        **extra,  # type: ignore[arg-type]  # numpy's stub lets **kwds match savez's allow_pickle: bool
    )
    return path


def export_kubric(clip: RawClip, root: str | Path) -> Path:
    """CoTracker3-Kubric release layout: <root>/<name>/{frames/%03d.png, depths/%03d.npy, <name>.npy}.

    As ``uq4r.data.kubric`` reads it: ``coords`` (N,T,2) raster coordinates (pixel centre + 0.5),
    ``visibility`` (N,T) occlusion flags, ``coords_depth`` (N,T) distance to the camera centre (NaN
    where a track is invalid), ``camera`` (Kubric ``focal_length`` / ``sensor_width`` mm,
    ``positions``, ``quaternions`` w,x,y,z camera-to-world in Blender axes), ``metadata``; depth maps
    are z. Needs one pinhole camera with square pixels and a centred principal point (Kubric's).
    """
    from uq4r.geometry import matrix_to_quaternion_xyzw

    sensor_width = 32.0  # mm, Kubric's default camera
    seq = Path(root) / clip.name
    t3, _, vis, val = _tracks_np(clip)
    T, _, H, W = clip.images.shape
    K = clip.intrinsics.double()
    centred = torch.tensor([[K[0, 0, 0], 0, W / 2 - 0.5], [0, K[0, 0, 0], H / 2 - 0.5], [0, 0, 1]], dtype=K.dtype)
    if not torch.allclose(K, centred.expand_as(K), atol=1e-4):
        raise ValueError(f"{clip.name}: Kubric cameras need fx == fy, a centred principal point and fixed intrinsics")
    c2w = invert_extrinsics(clip.extrinsics.double()) @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]).double())
    q = matrix_to_quaternion_xyzw(c2w[:, :3, :3])
    cam = transform_points(clip.extrinsics.double(), torch.from_numpy(t3).double())  # (T,N,3) OpenCV camera
    ok = torch.from_numpy(val) & (cam[..., 2] > 0)
    px = cam[..., :2] / cam[..., 2:].clamp_min(1e-9) * K[0, 0, 0] + K[0, :2, 2]
    px = torch.where(ok[..., None], px, torch.zeros_like(px))
    dist = torch.where(ok, cam.norm(dim=-1), torch.full_like(cam[..., 0], float("nan")))
    for i in range(T):
        write_png(seq / "frames" / f"{i:03d}.png", clip.images[i])
        (seq / "depths").mkdir(parents=True, exist_ok=True)
        np.save(seq / "depths" / f"{i:03d}.npy", _depth(clip)[i].numpy().astype(np.float32))
    ann = {
        "coords": np.transpose((px + 0.5).numpy().astype(np.float32), (1, 0, 2)),
        "visibility": np.transpose(~(vis & ok.numpy())),
        "coords_depth": np.transpose(dist.numpy().astype(np.float32)),
        "camera": {
            "focal_length": float(K[0, 0, 0]) / W * sensor_width,
            "sensor_width": float(sensor_width),
            "positions": c2w[:, :3, 3].numpy().astype(np.float32),
            "quaternions": q[:, [3, 0, 1, 2]].numpy().astype(np.float32),
        },
        "metadata": {"height": H, "width": W, "num_frames": T},
    }
    # a dict is saved as a pickled 0-d object array (CoTracker's format); numpy's stub only lists ArrayLike
    np.save(seq / f"{clip.name}.npy", ann, allow_pickle=True)  # type: ignore[arg-type]
    return seq


def _write_float16_png(path: Path, depth: np.ndarray) -> None:
    """Dynamic Replica / CO3D depth: float16 bits stored in a 16-bit PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), depth.astype(np.float16).view(np.uint16))


def export_dynamic_replica(clip: RawClip, root: str | Path, split: str = "train") -> Path:
    """Dynamic Replica layout: <root>/<split>/frame_annotations_<split>.jgz + <root>/<split>/<name>/{images,...}/.

    As facebookresearch/dynamic_stereo datasets/dynamic_stereo_datasets.py and co-tracker
    cotracker/datasets/dr_dataset.py read it: record paths relative to <root>/<split>, per-frame
    trajectory .pth with ``verts_inds_vis`` a per-point boolean mask. Cameras are written as
    PyTorch3D NDC-isotropic cameras (row-vector ``X_cam = X R + T``, +x left, +y up), the
    inverse of the reader's conversion to OpenCV. Returns the .jgz path.
    """
    root = Path(root) / split
    t3, t2, vis, val = _tracks_np(clip)
    H, W = clip.images.shape[-2:]
    s = min(H, W) / 2.0
    frames = []
    for i in range(clip.num_frames):
        img_rel = f"{clip.name}/images/{clip.name}_left-{i:06d}.png"
        dep_rel = f"{clip.name}/depths/{clip.name}_left-{i:06d}.geometric.png"
        tr_rel = f"{clip.name}/trajectories/{i:06d}.pth"
        write_png(root / img_rel, clip.images[i])
        _write_float16_png(root / dep_rel, _depth(clip)[i].numpy())
        (root / tr_rel).parent.mkdir(parents=True, exist_ok=True)
        ok = vis[i] & val[i]
        torch.save(
            {
                "traj_3d_world": torch.from_numpy(t3[i]),
                "traj_2d": torch.from_numpy(t2[i]),
                "verts_inds_vis": torch.from_numpy(ok.astype(bool)),
            },
            root / tr_rel,
        )
        E = clip.extrinsics[i].double()
        R_p3d = (P3D_FLIP.double() @ E[:3, :3]).T
        T_p3d = P3D_FLIP.double() @ E[:3, 3]
        K = clip.intrinsics[i].double()
        pp = [-((K[0, 2] + 0.5) - W / 2.0) / s, -((K[1, 2] + 0.5) - H / 2.0) / s]
        frames.append(
            {
                "sequence_name": clip.name,
                "camera_name": "left",
                "frame_number": i,
                "frame_timestamp": float(i),
                "image": {"path": img_rel, "size": [H, W]},
                "depth": {"path": dep_rel, "scale_adjustment": 1.0, "mask_path": None},
                "trajectories": {"path": tr_rel},
                "viewpoint": {
                    "R": R_p3d.tolist(),
                    "T": T_p3d.tolist(),
                    "focal_length": [float(K[0, 0] / s), float(K[1, 1] / s)],
                    "principal_point": [float(pp[0]), float(pp[1])],
                    "intrinsics_format": "ndc_isotropic",
                },
            }
        )
    path = root / f"frame_annotations_{split}.jgz"
    old = []
    if path.exists():
        with gzip.open(path, "rt") as f:
            old = [a for a in json.load(f) if a["sequence_name"] != clip.name]
    with gzip.open(path, "wt", encoding="utf8") as f:
        json.dump(old + frames, f)
    return path


def export_sintel(clip: RawClip, root: str | Path, pass_name: str = "final") -> Path:
    """MPI-Sintel layout: training/{<pass>,depth,camdata_left}/<name>/frame_%04d.{png,dpt,cam}."""
    tr = Path(root) / "training"
    H, W = clip.images.shape[-2:]
    for i in range(clip.num_frames):
        stem = f"frame_{i + 1:04d}"
        write_png(tr / pass_name / clip.name / f"{stem}.png", clip.images[i])
        (tr / "depth" / clip.name).mkdir(parents=True, exist_ok=True)
        with open(tr / "depth" / clip.name / f"{stem}.dpt", "wb") as f:
            f.write(struct.pack("<fii", SINTEL_TAG, W, H))
            f.write(_depth(clip)[i].numpy().astype("<f4").tobytes())
        (tr / "camdata_left" / clip.name).mkdir(parents=True, exist_ok=True)
        with open(tr / "camdata_left" / clip.name / f"{stem}.cam", "wb") as f:
            f.write(struct.pack("<f", SINTEL_TAG))
            f.write(clip.intrinsics[i].numpy().astype("<f8").tobytes())
            f.write(clip.extrinsics[i, :3].numpy().astype("<f8").tobytes())
    return tr


def export_folder(clip: RawClip, root: str | Path) -> Path:
    """Plain folder: <root>/<name>/rgb/%d.png + condition.npz (poses camera-to-world, depths, intrinsics)."""
    seq = Path(root) / clip.name
    for i in range(clip.num_frames):
        write_png(seq / "rgb" / f"{i}.png", clip.images[i])
    np.savez(
        seq / "condition.npz",
        poses=invert_extrinsics(clip.extrinsics).numpy(),
        depths=_depth(clip).numpy(),
        intrinsics=clip.intrinsics.numpy(),
    )
    return seq


_EXPORTERS: dict[str, Callable[[RawClip, Path], Path]] = {
    "pointodyssey": export_pointodyssey,
    "tapvid3d": export_tapvid3d,
    "kubric": export_kubric,
    "dynamic_replica": export_dynamic_replica,
    "sintel": export_sintel,
    "folder": export_folder,
}


def _write_tiny(export: Callable[[RawClip, Path], Path], root: Path) -> Path:
    """The smallest clip the registered readers' test configs use, written by ``export``."""
    return export(synthetic_raw_clip(seed=0, num_views=4, height=28, width=28, num_tracks=48), root)


for _fmt, _export in _EXPORTERS.items():
    register_synthetic_writer(_fmt, functools.partial(_write_tiny, _export))


def export_vkitti2(
    clip: RawClip, root: str | Path, scene: str = "Scene01", variation: str = "clone", baseline: float = 0.532725
) -> Path:
    """Virtual KITTI 2 layout (uq4r.data.vkitti2): Camera_0 = the clip, Camera_1 = it shifted ``baseline`` m right."""
    var = Path(root) / scene / variation
    shift = torch.eye(4)
    shift[0, 3] = -baseline
    cams = {0: clip.extrinsics, 1: shift @ clip.extrinsics}
    depth = _depth(clip)
    valid = clip.depth_valid if clip.depth_valid is not None else depth > 0
    for c in (0, 1):
        for i in range(clip.num_frames):
            p = var / "frames" / "rgb" / f"Camera_{c}" / f"rgb_{i:05d}.jpg"
            p.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(p), _u8(clip.images[i]), [cv2.IMWRITE_JPEG_QUALITY, 95]):
                raise OSError(f"cannot write {p}")
            cm = np.clip(np.round(depth[i].numpy() * 100.0), 1, 65534).astype(np.uint16)
            cm[~valid[i].numpy()] = 65535  # the far plane: sky
            d = var / "frames" / "depth" / f"Camera_{c}" / f"depth_{i:05d}.png"
            d.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(d), cm):
                raise OSError(f"cannot write {d}")
    intr = ["frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]"]
    extr = ["frame cameraID r1,1 r1,2 r1,3 t1 r2,1 r2,2 r2,3 t2 r3,1 r3,2 r3,3 t3 0 0 0 1"]
    for i in range(clip.num_frames):
        K = clip.intrinsics[i].tolist()
        for c in (0, 1):
            intr.append(f"{i} {c} {K[0][0]:.10g} {K[1][1]:.10g} {K[0][2]:.10g} {K[1][2]:.10g}")
            extr.append(f"{i} {c} " + " ".join(f"{v:.10g}" for v in cams[c][i].reshape(-1).tolist()))
    (var / "intrinsic.txt").write_text("\n".join(intr) + "\n")
    (var / "extrinsic.txt").write_text("\n".join(extr) + "\n")
    return var


def export_hypersim(
    clip: RawClip,
    root: str | Path,
    scene: str = "ai_001_001",
    camera: str = "cam_00",
    meters_per_asset_unit: float = 0.0254,
) -> Path:
    """Hypersim layout (uq4r.data.hypersim), with a ``metadata_camera_parameters.csv`` row for the scene at root."""
    import h5py

    from uq4r.data.hypersim import GL_TO_CV

    out = Path(root) / scene
    H, W = clip.images.shape[-2:]
    depth = _depth(clip).double()
    valid = clip.depth_valid if clip.depth_valid is not None else depth > 0
    c2w = invert_extrinsics(clip.extrinsics.double())
    F = torch.from_numpy(GL_TO_CV)
    detail = out / "_detail" / camera
    detail.mkdir(parents=True, exist_ok=True)
    (out / "_detail" / "metadata_scene.csv").write_text(
        f"parameter_name,parameter_value\nmeters_per_asset_unit,{meters_per_asset_unit!r}\n"
    )
    with h5py.File(detail / "camera_keyframe_orientations.hdf5", "w") as f:
        f.create_dataset("dataset", data=(c2w[:, :3, :3] @ F).numpy())
    with h5py.File(detail / "camera_keyframe_positions.hdf5", "w") as f:
        f.create_dataset("dataset", data=(c2w[:, :3, 3] / meters_per_asset_unit).numpy())
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    for i in range(clip.num_frames):
        stem = f"frame.{i:04d}"
        p = out / "images" / f"scene_{camera}_final_preview" / f"{stem}.tonemap.jpg"
        p.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(p), _u8(clip.images[i]), [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise OSError(f"cannot write {p}")
        rays = torch.stack([x, y, torch.ones_like(x)], -1) @ torch.linalg.inv(clip.intrinsics[i].double()).T
        dist = torch.where(valid[i], depth[i] * rays.norm(dim=-1), torch.full_like(depth[i], float("nan")))
        g = out / "images" / f"scene_{camera}_geometry_hdf5" / f"{stem}.depth_meters.hdf5"
        g.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(g, "w") as f:
            f.create_dataset("dataset", data=dist.numpy().astype(np.float16), compression="gzip")
    # M_proj whose NDC -> pixel mapping (pixel centres at -1 + (2i+1)/W) gives the clip's K with no rotation
    S = torch.tensor(
        [[W / 2.0, 0.0, W / 2.0 - 0.5], [0.0, -H / 2.0, H / 2.0 - 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    P3 = torch.linalg.inv(S) @ clip.intrinsics[0].double() @ F
    M = torch.zeros(4, 4, dtype=torch.float64)
    M[0, :3], M[1, :3], M[3, :3] = P3[0], P3[1], P3[2]
    M[2, 2], M[2, 3] = -1001.0 / 999.0, -2000.0 / 999.0
    cols = ["scene_name", "settings_output_img_height", "settings_output_img_width", "settings_units_info_meters_scale"]
    cols += [f"M_proj_{r}{c}" for r in range(4) for c in range(4)]
    vals = [scene, f"{float(H)}", f"{float(W)}", repr(meters_per_asset_unit)]
    vals += [repr(v) for v in M.reshape(-1).tolist()]
    (Path(root) / "metadata_camera_parameters.csv").write_text(",".join(cols) + "\n" + ",".join(vals) + "\n")
    return out


for _fmt, _export in {"vkitti2": export_vkitti2, "hypersim": export_hypersim}.items():
    register_synthetic_writer(_fmt, functools.partial(_write_tiny, _export))
