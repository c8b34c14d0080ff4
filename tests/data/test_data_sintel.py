"""The Sintel reader on files written the way MPI-Sintel's own I/O writes them.

Fixture writers follow the MPI-Sintel SDK ``sintel_io.py`` (v1.0, J. Wulff; copy read in
cianhwang/pyFusion ``sintel_io.py``): ``depth_write`` writes the 4 bytes 'PIEH', int32 width,
int32 height, then float32 depth row-major; ``cam_write`` writes 'PIEH', the 3x3 intrinsics and
the 3x4 world-to-camera matrix, both float64 row-major. Frames are ``frame_%04d.png`` from 1.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from uq4r.data.sintel import SintelDataset, read_cam, read_dpt

TAG = b"PIEH"


def _depth_write(path, depth: np.ndarray) -> None:
    h, w = depth.shape
    with open(path, "wb") as f:
        f.write(TAG)
        np.array(w).astype(np.int32).tofile(f)
        np.array(h).astype(np.int32).tofile(f)
        depth.astype(np.float32).tofile(f)


def _cam_write(path, M: np.ndarray, N: np.ndarray) -> None:
    with open(path, "wb") as f:
        f.write(TAG)
        M.astype("float64").tofile(f)
        N.astype("float64").tofile(f)


def _scene(root, T: int = 4, H: int = 28, W: int = 42) -> dict:
    tr = root / "training"
    for sub in ("final/alley_1", "depth/alley_1", "camdata_left/alley_1"):
        (tr / sub).mkdir(parents=True)
    K = np.array([[30.0, 0, 20.5], [0, 30.0, 13.5], [0, 0, 1]])
    depths, poses = [], []
    for k in range(T):
        stem = f"frame_{k + 1:04d}"
        cv2.imwrite(str(tr / "final/alley_1" / f"{stem}.png"), np.full((H, W, 3), 40 * k, np.uint8))
        d = 2.0 + 0.1 * k + np.arange(H * W, dtype=np.float32).reshape(H, W) / (H * W)
        N = np.hstack([np.eye(3), np.array([[0.0], [0.0], [0.25 * k]])])
        _depth_write(tr / "depth/alley_1" / f"{stem}.dpt", d)
        _cam_write(tr / "camdata_left/alley_1" / f"{stem}.cam", K, N)
        depths.append(d)
        poses.append(N)
    return {"K": K, "depths": np.stack(depths), "poses": np.stack(poses)}


def test_sintel_io_files_read_right(tmp_path):
    gt = _scene(tmp_path)
    d = read_dpt(tmp_path / "training/depth/alley_1/frame_0002.dpt")
    np.testing.assert_array_equal(d.numpy(), gt["depths"][1])
    K, E = read_cam(tmp_path / "training/camdata_left/alley_1/frame_0003.cam")
    np.testing.assert_allclose(K.numpy(), gt["K"], atol=1e-6)
    np.testing.assert_allclose(E[:3].numpy(), gt["poses"][2], atol=1e-6)
    np.testing.assert_array_equal(E[3].numpy(), [0, 0, 0, 1])
    ds = SintelDataset(str(tmp_path), num_views=3, num_queries=16)
    assert ds.sequence_length(0) == 4
    clip = ds.load_frames(0, torch.tensor([0, 2, 3]))
    np.testing.assert_allclose(clip.depth.numpy(), gt["depths"][[0, 2, 3]], rtol=1e-6)
    np.testing.assert_allclose(clip.extrinsics[:, 2, 3].numpy(), [0.0, 0.5, 0.75], atol=1e-6)


def test_a_truncated_dpt_fails_naming_the_file(tmp_path):
    _scene(tmp_path)
    bad = tmp_path / "training/depth/alley_1/frame_0001.dpt"
    bad.write_bytes(bad.read_bytes()[:40])
    with pytest.raises(ValueError, match="frame_0001.dpt"):
        read_dpt(bad)
