"""PLY writer/reader round trips, prediction-dict checks and depth -> world points."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uq4r import geometry
from uq4r.io.export import NPZ_KEYS, check_predictions, read_ply, world_points, write_ply


def test_ply_round_trip_binary(tmp_path):
    g = np.random.default_rng(0)
    pts = g.normal(size=(500, 3)).astype(np.float32)
    cols = g.integers(0, 256, size=(500, 3), dtype=np.uint8)
    conf = g.random(500).astype(np.float32)
    write_ply(tmp_path / "a.ply", pts, cols, conf)
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(back["points"], pts)
    np.testing.assert_array_equal(back["colors"], cols)
    np.testing.assert_array_equal(back["confidence"], conf)
    head = (tmp_path / "a.ply").read_bytes()[:200].decode("ascii", errors="replace")
    assert "format binary_little_endian 1.0" in head and "element vertex 500" in head and "property uchar red" in head
    # float colours in [0, 1] are quantized; no colours at all is fine; empty clouds are valid files
    write_ply(tmp_path / "b.ply", pts[:3], np.array([[0, 0.5, 1.0]] * 3))
    assert read_ply(tmp_path / "b.ply")["colors"].tolist() == [[0, 128, 255]] * 3
    write_ply(tmp_path / "c.ply", pts[:4])
    assert set(read_ply(tmp_path / "c.ply")) == {"points"}
    write_ply(tmp_path / "d.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert read_ply(tmp_path / "d.ply")["points"].shape == (0, 3)


def test_ply_reads_ascii_and_rejects_bad_files(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 0\n"
        "property list uchar int vertex_indices\nend_header\n1 2 3 10 20 30\n4 5 6 40 50 60\n"
    )
    d = read_ply(tmp_path / "a.ply")
    assert d["points"].tolist() == [[1, 2, 3], [4, 5, 6]] and d["colors"].tolist() == [[10, 20, 30], [40, 50, 60]]
    write_ply(tmp_path / "t.ply", np.ones((10, 3)))
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-7])
    with pytest.raises(ValueError, match="truncated"):
        read_ply(tmp_path / "t.ply")
    (tmp_path / "x.ply").write_text("hello")
    with pytest.raises(ValueError, match="not a PLY"):
        read_ply(tmp_path / "x.ply")
    with pytest.raises(FileNotFoundError):
        read_ply(tmp_path / "none.ply")
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        write_ply(tmp_path / "y.ply", np.ones((4, 2)))
    with pytest.raises(ValueError, match="colors"):
        write_ply(tmp_path / "y.ply", np.ones((4, 3)), np.ones((3, 3), np.uint8))


def _fake(T=2, H=14, W=28, Q=5, hf=7, wf=14) -> dict:
    z = np.zeros
    return {
        "images": z((T, H, W, 3), np.uint8),
        "frame_indices": np.arange(T),
        "image_size": np.array([H, W]),
        "original_size": np.array([H, W]),
        "extrinsics_w2c": np.tile(np.eye(4, dtype=np.float32), (T, 1, 1)),
        "intrinsics": np.tile(np.eye(3, dtype=np.float32), (T, 1, 1)),
        "depth": z((T, H, W), np.float32),
        "depth_conf": z((T, H, W), np.float32),
        "tracks_3d": z((T, Q, 3), np.float32),
        "tracks_2d": z((T, Q, 2), np.float32),
        "track_visibility": z((T, Q), bool),
        "track_vis_prob": z((T, Q), np.float32),
        "track_conf": z((T, Q), np.float32),
        "track_queries": z((Q, 2), np.float32),
        "track_source": np.array(0),
        "flow": z((T, hf, wf, 3), np.float32),
        "flow_pairs": z((T, 2), np.int64),
        "flow_stride": np.array(2),
        "motion_mask": z((T, hf, wf), bool),
        "metres_per_unit": np.array(1.0),
        "motion_threshold_m": np.array(0.02),
    }


def test_check_predictions_names_the_problem():
    pred = _fake()
    check_predictions(pred)
    assert set(pred) == set(NPZ_KEYS) - {"windows", "window_sim3"}
    bad = dict(pred)
    del bad["depth"]
    with pytest.raises(KeyError, match="depth"):
        check_predictions(bad)
    bad = dict(pred, tracks_2d=np.zeros((2, 6, 2), np.float32))
    with pytest.raises(ValueError, match=r"tracks_2d.*Q=6"):
        check_predictions(bad)
    bad = dict(pred, track_visibility=np.zeros((2, 5), np.float32))
    with pytest.raises(ValueError, match="track_visibility.*dtype"):
        check_predictions(bad)
    with pytest.raises(KeyError, match="undocumented"):
        check_predictions(dict(pred, extra=np.zeros(1)))
    with pytest.raises(ValueError, match="image_size"):
        check_predictions(dict(pred, image_size=np.array([28, 14])))


def test_world_points_reproject_into_every_camera():
    g = torch.Generator().manual_seed(0)
    T, H, W = 3, 14, 21
    E = torch.eye(4).repeat(T, 1, 1)
    q = torch.nn.functional.normalize(torch.randn(T, 4, generator=g) * 0.1 + torch.tensor([0, 0, 0, 1.0]), dim=-1)
    E[:, :3, :3] = geometry.quaternion_xyzw_to_matrix(q)
    E[:, :3, 3] = torch.randn(T, 3, generator=g)
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 28.0, (H - 1) / 2], [0, 0, 1]]).repeat(T, 1, 1)
    depth = 1 + torch.rand(T, H, W, generator=g)
    P = world_points(depth.numpy(), K.numpy(), E.numpy())
    cam = geometry.transform_points(E[:, None], torch.from_numpy(P).reshape(T, 1, H * W, 3))[:, 0]
    uv, z = geometry.project(cam, K, H, W)
    np.testing.assert_allclose(z.reshape(T, H, W).numpy(), depth.numpy(), rtol=1e-5)
    grid = geometry.pixel_grid(H, W).expand(T, -1, -1)
    np.testing.assert_allclose(uv.numpy(), grid.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="depth"):
        world_points(depth.numpy()[0], K.numpy(), E.numpy())
