"""Dynamic Replica reader against files written the way the official code reads and writes them.

Fixture, field by field:
* layout ``<root>/<split>/frame_annotations_<split>.jgz``, record paths relative to
  ``<root>/<split>``: facebookresearch/dynamic_stereo ``datasets/dynamic_stereo_datasets.py``
  lines 329-350 (and co-tracker ``cotracker/datasets/dr_dataset.py`` lines 65-69, 126-128);
* records: facebookresearch/pytorch3d ``pytorch3d/implicitron/dataset/types.py``
  ``FrameAnnotation`` / ``ImageAnnotation`` / ``DepthAnnotation`` / ``ViewpointAnnotation``
  (``intrinsics_format`` omitted = its default ``ndc_norm_image_bounds``) plus ``camera_name``
  (dynamic_stereo line 39) and ``trajectories`` {"path"} (co-tracker line 127), gzipped JSON as
  types.py ``dump_dataclass_jgzip`` writes;
* depth: float16 bits in a 16-bit PNG (dynamic_stereo ``_load_16big_png_depth``, lines 65-74);
* trajectories: ``torch.save`` of a dict with ``traj_3d_world`` (N,3), ``traj_2d``,
  ``verts_inds_vis`` (N,) bool and ``img`` (co-tracker lines 129-134).
Cameras: a PyTorch3D camera (``X_cam = X_world R + T``, NDC ``x = f X/Z + p``, +x left / +y up,
pixel corners at integers: dynamic_stereo line 101 ``principal_point_px = half - p * rescale``).
World points are built here from chosen pixel centres and depths through those formulas, so
the test checks the reader's K and E against independent numbers.
"""

from __future__ import annotations

import gzip
import json
import pickle
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from pickle_payloads import creates

from uq4r.data import format_writers as ex
from uq4r.data.dynamic_replica import DynamicReplicaDataset, pytorch3d_to_opencv, read_trajectory_pth
from uq4r.data.sample import validate_sample
from uq4r.data.sampler import ClipDataset, RawClip

H, W, NF = 24, 40, 3
# pixel centres (x, y), z-depth (float16-exact) per point; the same pixels in every left frame
PIX = np.array([[3, 4], [20, 11], [35, 20], [8, 17], [27, 2]], dtype=np.float64)
Z = np.array([2.5, 3.25, 4.0, 1.5, 6.0])
VIS = np.array([[1, 0, 1, 1, 0], [1, 1, 0, 1, 1], [0, 1, 1, 1, 0]], dtype=bool)  # per frame, per point


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _scale(fmt: str | None) -> np.ndarray:
    half = np.array([W / 2.0, H / 2.0])
    return half if fmt in (None, "ndc_norm_image_bounds") else np.full(2, half.min())


def _world_points(R: np.ndarray, T: np.ndarray, f: np.ndarray, p: np.ndarray, fmt: str | None) -> np.ndarray:
    """PIX / Z back through a PyTorch3D camera: screen corner coords -> NDC -> camera -> world."""
    half, sc = np.array([W / 2.0, H / 2.0]), _scale(fmt)
    ndc = (half - (PIX + 0.5)) / sc  # the centre of our pixel x sits at screen coordinate x + 0.5
    cam = np.concatenate([(ndc - p) / f * Z[:, None], Z[:, None]], 1)
    return (cam - T) @ R.T  # X_cam = X_world R + T, R orthonormal


def write_official_split(root: Path, split: str = "train", fmt: str | None = None, seqs=("seq_a",)) -> Path:
    """Left and right camera records of ``seqs`` (NF frames each) under <root>/<split>."""
    base = root / split
    records = []
    for name in seqs:
        for cam_name, dx in (("left", 0.0), ("right", 0.12)):
            for i in range(NF):
                R, T = _rot(0.1 * i), np.array([0.05 * i + dx, -0.02 * i, 0.3])
                f, p = np.array([1.4, 2.2]), np.array([0.05, -0.03])
                world = _world_points(R, T, f, p, fmt)
                img_rel = f"{name}/images/{name}_{cam_name}-{i:04d}.png"
                dep_rel = f"{name}/depths/{name}_{cam_name}-{i:04d}.geometric.png"
                trj_rel = f"{name}/trajectories/{cam_name}-{i:06d}.pth"
                (base / img_rel).parent.mkdir(parents=True, exist_ok=True)
                (base / dep_rel).parent.mkdir(parents=True, exist_ok=True)
                (base / trj_rel).parent.mkdir(parents=True, exist_ok=True)
                img = np.random.default_rng(i).integers(0, 255, (H, W, 3), dtype=np.uint8)
                cv2.imwrite(str(base / img_rel), img)
                depth = np.zeros((H, W), np.float32)  # 0 = no depth
                depth[PIX[:, 1].astype(int), PIX[:, 0].astype(int)] = Z / 2.0  # stored as depth / scale_adjustment
                cv2.imwrite(str(base / dep_rel), depth.astype(np.float16).view(np.uint16))
                if cam_name == "left":
                    torch.save(
                        {
                            "traj_3d_world": torch.from_numpy(world).float(),
                            "traj_2d": torch.from_numpy(np.concatenate([PIX, Z[:, None]], 1)).float(),
                            "verts_inds_vis": torch.from_numpy(VIS[i]),
                            "img": torch.from_numpy(img),
                        },
                        base / trj_rel,
                    )
                viewpoint = {
                    "R": R.tolist(),
                    "T": T.tolist(),
                    "focal_length": f.tolist(),
                    "principal_point": p.tolist(),
                }
                if fmt is not None:
                    viewpoint["intrinsics_format"] = fmt
                records.append(
                    {
                        "sequence_name": name,
                        "frame_number": i,
                        "frame_timestamp": i / 30.0,
                        "image": {"path": img_rel, "size": [H, W]},
                        "depth": {"path": dep_rel, "scale_adjustment": 2.0, "mask_path": None},
                        "mask": None,
                        "viewpoint": viewpoint,
                        "meta": None,
                        "camera_name": cam_name,
                        "trajectories": {"path": trj_rel} if cam_name == "left" else None,
                    }
                )
    path = base / f"frame_annotations_{split}.jgz"
    with gzip.GzipFile(path, "wb") as fh:  # as types.py dump_dataclass_jgzip
        fh.write(json.dumps(records).encode("utf8"))
    return path


def _check_projection(r: RawClip) -> None:
    """K [E X] of the world points lands on their pixels, at their depth; depth maps agree there."""
    for i in range(r.num_frames):
        X = torch.cat([r.tracks_3d[i], torch.ones(len(PIX), 1)], 1)
        cam = (r.extrinsics[i] @ X.T).T[:, :3]
        uv = (r.intrinsics[i] @ (cam / cam[:, 2:]).T).T[:, :2]
        assert torch.allclose(uv, torch.from_numpy(PIX).float(), atol=1e-3), (i, uv)
        assert torch.allclose(cam[:, 2], torch.from_numpy(Z).float(), atol=1e-5)
        px = torch.from_numpy(PIX).long()
        assert torch.allclose(r.depth[i, px[:, 1], px[:, 0]], torch.from_numpy(Z).float())  # x scale_adjustment


def test_official_layout_reads_right(tmp_path):
    write_official_split(tmp_path / "dynamic_replica")
    ds = DynamicReplicaDataset(str(tmp_path / "dynamic_replica"), num_views=3, num_queries=32, max_side=None)
    assert len(ds.sequences) == 1 and ds.sequence_length(0) == NF  # the right camera is not read
    r = ds.load_frames(0, torch.arange(NF))
    _check_projection(r)  # intrinsics_format omitted: implicitron's default ndc_norm_image_bounds
    assert torch.equal(r.track_visible, torch.from_numpy(VIS))  # verts_inds_vis is a per-point mask
    assert r.depth_valid.sum() == NF * len(PIX)  # depth 0 elsewhere: invalid
    s = ds[0]
    validate_sample(s)
    assert s["query_valid"].any()


def test_isotropic_intrinsics_and_the_split_folder_as_root(tmp_path):
    write_official_split(tmp_path, split="valid", fmt="ndc_isotropic")
    ds = DynamicReplicaDataset(str(tmp_path / "valid"), split="valid")
    _check_projection(ds.load_frames(0, torch.tensor([0, 2])))


def test_not_found_says_what_was_looked_for(tmp_path):
    write_official_split(tmp_path, split="valid")
    with pytest.raises(FileNotFoundError) as e:
        DynamicReplicaDataset(str(tmp_path), split="train")
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path / "train" / "frame_annotations_train.jgz") in msg
    assert str(tmp_path / "frame_annotations_train.jgz") in msg and "valid/frame_annotations_valid.jgz" in msg


def test_pytorch3d_camera_conversion_known_values():
    # identity PyTorch3D camera = OpenCV camera rotated 180 deg about z; pp 0 = image centre
    vp = {"R": np.eye(3).tolist(), "T": [1.0, 2.0, 3.0], "focal_length": [2.0, 2.0], "principal_point": [0.0, 0.0]}
    E, K = pytorch3d_to_opencv({**vp, "intrinsics_format": "ndc_isotropic"}, 100, 200)
    assert torch.allclose(E[:3, :3], torch.diag(torch.tensor([-1.0, -1.0, 1.0])))
    assert torch.allclose(E[:3, 3], torch.tensor([-1.0, -2.0, 3.0]))
    assert torch.allclose(K, torch.tensor([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]]))
    _, K = pytorch3d_to_opencv(vp, 100, 200)  # default: scale W/2 along x, H/2 along y
    assert torch.allclose(K, torch.tensor([[200.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]]))


def test_layout_violations_fail_with_one_line_errors(tmp_path):
    jgz = write_official_split(tmp_path)
    with gzip.open(jgz, "rt") as fh:
        recs = json.load(fh)
    del recs[0]["viewpoint"]["R"]
    with gzip.open(jgz, "wt") as fh:
        json.dump(recs, fh)
    with pytest.raises(ValueError, match="'R'") as e:
        DynamicReplicaDataset(str(tmp_path), strict=True)
    assert str(jgz) in str(e.value) and "\n" not in str(e.value)
    trj = tmp_path / "train" / "seq_a" / "trajectories" / "left-000001.pth"
    t = torch.load(trj, weights_only=True)
    torch.save({**t, "verts_inds_vis": torch.nonzero(t["verts_inds_vis"])[:, 0]}, trj)  # indices, not a mask
    with pytest.raises(ValueError, match=r"'verts_inds_vis' must be a per-point mask of shape \(5,\)") as e:
        read_trajectory_pth(trj)
    assert str(trj) in str(e.value)
    torch.save({k: v for k, v in t.items() if k != "traj_3d_world"}, trj)
    with pytest.raises(KeyError, match="missing key 'traj_3d_world'") as e:
        read_trajectory_pth(trj)
    assert str(trj) in str(e.value)


def test_a_pickle_trajectory_runs_nothing_and_its_clip_is_skipped(tmp_path):
    write_official_split(tmp_path, seqs=("seq_a", "seq_b"))
    marker = tmp_path / "created_by_pickle"
    bad = tmp_path / "train" / "seq_a" / "trajectories" / "left-000000.pth"
    torch.save({"traj_3d_world": torch.zeros(5, 3), "verts_inds_vis": creates(marker)}, bad)
    with pytest.raises(ValueError, match="refused, it needs pickle code") as e:
        read_trajectory_pth(bad)
    assert str(bad) in str(e.value) and not marker.exists()
    ds = DynamicReplicaDataset(str(tmp_path), num_views=3, num_queries=16, max_side=None, max_stride=1)
    with pytest.warns(UserWarning, match=r"skipping sample 0 \(sequence seq_a\): .*left-000000.pth: refused"):
        s = ds[0]  # seq_a's clip always holds frame 0 (3 frames of 3): the next sample is drawn
    validate_sample(s)
    assert not marker.exists()


def test_sampler_skips_clips_whose_files_raise_unpickling_errors():
    class Flaky(ClipDataset):
        def __init__(self) -> None:
            super().__init__(num_views=2, num_queries=8, max_side=None)
            self.sequences = ["bad", "good"]

        def sequence_length(self, i: int) -> int:
            return 2

        def load_frames(self, i: int, frames: torch.Tensor) -> RawClip:
            if self.sequences[i] == "bad":
                raise pickle.UnpicklingError("/data/x.pth: global 'os.system' is not allowed")
            c = ex.synthetic_raw_clip(seed=0, num_views=2, height=14, width=14, num_tracks=8)
            return c.select(frames)

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = Flaky()[0]
    validate_sample(s)
    assert any("skipping sample 0" in str(x.message) and "/data/x.pth" in str(x.message) for x in w)


# ----------------------------------------------------------------------------- exporter round trip
def test_exporter_round_trip_in_the_official_layout(tmp_path):
    clip = ex.synthetic_raw_clip(seed=4, num_views=3, height=20, width=28, num_tracks=40)
    path = ex.export_dynamic_replica(clip, tmp_path)
    assert path == tmp_path / "train" / "frame_annotations_train.jgz"
    r = DynamicReplicaDataset(str(tmp_path)).load_frames(0, torch.arange(3))
    assert (r.images - clip.images).abs().max() <= 1.0 / 255 + 1e-6
    assert torch.allclose(r.depth, clip.depth, rtol=1e-3)  # float16
    assert torch.allclose(r.intrinsics, clip.intrinsics, atol=1e-4)
    assert torch.allclose(r.extrinsics, clip.extrinsics, atol=1e-4)
    assert torch.allclose(r.tracks_3d, clip.tracks_3d, atol=1e-5)
    assert torch.equal(r.track_visible, clip.track_visible & clip.track_valid)
