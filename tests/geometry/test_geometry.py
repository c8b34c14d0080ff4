import math

import torch

from uq4r import geometry as G


def _random_extrinsics(n: int) -> torch.Tensor:
    q = torch.randn(n, 4)
    E = torch.eye(4).repeat(n, 1, 1)
    E[:, :3, :3] = G.quaternion_xyzw_to_matrix(q)
    E[:, :3, 3] = torch.randn(n, 3)
    return E


def test_camera_encoding_round_trip():
    torch.manual_seed(0)
    H, W = 48, 64
    E = _random_extrinsics(16).double()
    K = torch.zeros(16, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = torch.rand(16) * 100 + 40
    K[:, 1, 1] = torch.rand(16) * 100 + 40
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = (W - 1) / 2, (H - 1) / 2, 1
    enc = G.extrinsics_intrinsics_to_encoding(E, K, H, W)
    assert enc.shape == (16, 9) and (enc[:, 6] >= 0).all()  # w >= 0
    E2, K2 = G.encoding_to_extrinsics_intrinsics(enc, H, W)
    torch.testing.assert_close(E2, E, atol=1e-5, rtol=0)
    torch.testing.assert_close(K2, K, atol=1e-5, rtol=0)
    enc2 = G.extrinsics_intrinsics_to_encoding(E2, K2, H, W)
    torch.testing.assert_close(enc2, enc, atol=1e-5, rtol=0)


def test_fov_order_is_vertical_then_horizontal():
    K = torch.tensor([[50.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    enc = G.extrinsics_intrinsics_to_encoding(torch.eye(4), K, 48, 64)
    assert math.isclose(enc[7].item(), 2 * math.atan(24 / 100), rel_tol=1e-6)
    assert math.isclose(enc[8].item(), 2 * math.atan(32 / 50), rel_tol=1e-6)
    torch.testing.assert_close(enc[:7], torch.tensor([0, 0, 0, 0, 0, 0, 1.0]))


def test_project_unproject_round_trip_pixel_centres():
    H, W = 6, 8
    K = torch.tensor([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    depth = torch.rand(H, W) + 1
    pts = G.unproject_depth(depth, K).reshape(-1, 3)
    uv, z = G.project(pts, K, H, W)
    torch.testing.assert_close(uv, G.pixel_grid(H, W), atol=1e-5, rtol=0)
    torch.testing.assert_close(z, depth.reshape(-1))


def test_invert_and_transform():
    E = _random_extrinsics(3)
    torch.testing.assert_close(E @ G.invert_extrinsics(E), torch.eye(4).expand(3, 4, 4), atol=1e-5, rtol=0)
    p = torch.randn(3, 5, 3)
    back = G.transform_points(G.invert_extrinsics(E), G.transform_points(E, p))
    torch.testing.assert_close(back, p, atol=1e-5, rtol=0)
