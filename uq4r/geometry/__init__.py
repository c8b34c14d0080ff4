"""Camera conventions shared by model, data and evaluation.

Conventions (docs/conventions.md): extrinsics are 4x4 **world-to-camera** (OpenCV axes: x right,
y down, z forward); intrinsics are OpenCV 3x3 with the centre of pixel (row i, col j) at
(x=j, y=i); normalized image coordinates follow ``align_corners=False``:
``u = (x + 0.5) / W * 2 - 1``. The 9-D camera encoding is VGGT's ``absT_quaR_FoV``:
``[tx, ty, tz, qx, qy, qz, qw, fov_v, fov_h]`` (quaternion scalar last, FoV vertical
then horizontal, principal point at the image centre ``((W-1)/2, (H-1)/2)``).

Beside these: ``uq4r.geometry.align`` (Umeyama Sim(3) / SE(3), median scale: long-input windows
and metrics) and ``uq4r.geometry.motion`` (motion masks from scene flow, frame-0 tracks,
dynamic-track subsets: predict and metrics).
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix as _k_q2r
from kornia.geometry.conversions import rotation_matrix_to_quaternion as _k_r2q
from torch import Tensor

__all__ = [
    "quaternion_multiply_xyzw",
    "pixel_to_normalized",
    "normalized_to_pixel",
    "project",
    "unproject_depth",
    "transform_points",
    "invert_extrinsics",
    "quaternion_xyzw_to_matrix",
    "matrix_to_quaternion_xyzw",
    "extrinsics_intrinsics_to_encoding",
    "encoding_to_extrinsics_intrinsics",
    "pixel_grid",
]


def _check_last(x: Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name} must have last dimension {n}, got shape {tuple(x.shape)}")


def pixel_to_normalized(xy: Tensor, height: int, width: int) -> Tensor:
    """Pixel coords (..., 2) as (x, y) -> normalized [-1, 1] (align_corners=False)."""
    _check_last(xy, 2, "xy")
    size = xy.new_tensor([width, height])
    return (xy + 0.5) / size * 2.0 - 1.0


def normalized_to_pixel(uv: Tensor, height: int, width: int) -> Tensor:
    """Normalized coords (..., 2) -> pixel coords (x, y) (inverse of pixel_to_normalized)."""
    _check_last(uv, 2, "uv")
    size = uv.new_tensor([width, height])
    return (uv + 1.0) * 0.5 * size - 0.5


def pixel_grid(height: int, width: int, stride: int = 1, device=None, dtype=torch.float32) -> Tensor:
    """Normalized uv of pixel centres on a strided grid: (h*w, 2), row-major (y outer)."""
    ys = torch.arange(0, height, stride, device=device, dtype=dtype)
    xs = torch.arange(0, width, stride, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    xy = torch.stack([gx, gy], dim=-1).reshape(-1, 2)
    return pixel_to_normalized(xy, height, width)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply 4x4 transforms (..., 4, 4) to points (..., N, 3) -> (..., N, 3)."""
    _check_last(points, 3, "points")
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must be (..., 4, 4), got {tuple(T.shape)}")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def invert_extrinsics(T: Tensor) -> Tensor:
    """Invert rigid 4x4 transforms (..., 4, 4) in closed form."""
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must be (..., 4, 4), got {tuple(T.shape)}")
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def project(points_cam: Tensor, K: Tensor, height: int, width: int, eps: float = 1e-8) -> tuple[Tensor, Tensor]:
    """Camera-frame points (..., N, 3) with K (..., 3, 3) -> (normalized uv (..., N, 2), z (..., N))."""
    _check_last(points_cam, 3, "points_cam")
    z = points_cam[..., 2]
    zs = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    x = points_cam[..., 0] / zs
    y = points_cam[..., 1] / zs
    fx, fy = K[..., 0, 0].unsqueeze(-1), K[..., 1, 1].unsqueeze(-1)
    cx, cy = K[..., 0, 2].unsqueeze(-1), K[..., 1, 2].unsqueeze(-1)
    px = torch.stack([fx * x + cx, fy * y + cy], dim=-1)
    return pixel_to_normalized(px, height, width), z


def unproject_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Depth maps (..., H, W) with K (..., 3, 3) -> camera-frame points (..., H, W, 3)."""
    H, W = depth.shape[-2:]
    ys = torch.arange(H, device=depth.device, dtype=depth.dtype)
    xs = torch.arange(W, device=depth.device, dtype=depth.dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    fx = K[..., 0, 0][..., None, None]
    fy = K[..., 1, 1][..., None, None]
    cx = K[..., 0, 2][..., None, None]
    cy = K[..., 1, 2][..., None, None]
    X = (gx - cx) / fx * depth
    Y = (gy - cy) / fy * depth
    return torch.stack([X, Y, depth], dim=-1)


def quaternion_multiply_xyzw(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a (x) b of scalar-last quaternions (..., 4) -> (..., 4); R(a (x) b) = R(a) R(b)."""
    if a.shape[-1] != 4 or b.shape[-1] != 4:
        raise ValueError(f"quaternions must be (..., 4), got {tuple(a.shape)} and {tuple(b.shape)}")
    x1, y1, z1, w1 = a.unbind(-1)
    x2, y2, z2, w2 = b.unbind(-1)
    return torch.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        dim=-1,
    )


def quaternion_xyzw_to_matrix(q: Tensor) -> Tensor:
    """Quaternions (..., 4) scalar-last (x, y, z, w) -> rotation matrices (..., 3, 3)."""
    _check_last(q, 4, "quaternion")
    wxyz = torch.cat([q[..., 3:], q[..., :3]], dim=-1)
    wxyz = wxyz / wxyz.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return _k_q2r(wxyz)


def matrix_to_quaternion_xyzw(R: Tensor, canonical: bool = True) -> Tensor:
    """Rotation matrices (..., 3, 3) -> quaternions (..., 4) (x, y, z, w); w >= 0 if canonical."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {tuple(R.shape)}")
    wxyz = _k_r2q(R.contiguous())
    q = torch.cat([wxyz[..., 1:], wxyz[..., :1]], dim=-1)
    if canonical:
        q = torch.where(q[..., 3:] < 0, -q, q)
    return q


def extrinsics_intrinsics_to_encoding(extrinsics: Tensor, intrinsics: Tensor, height: int, width: int) -> Tensor:
    """World-to-camera (..., 4, 4) or (..., 3, 4) + K (..., 3, 3) -> 9-D encoding (..., 9)."""
    if extrinsics.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"extrinsics must be (..., 4, 4) or (..., 3, 4), got {tuple(extrinsics.shape)}")
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must be (..., 3, 3), got {tuple(intrinsics.shape)}")
    R = extrinsics[..., :3, :3]
    t = extrinsics[..., :3, 3]
    q = matrix_to_quaternion_xyzw(R)
    fov_v = 2.0 * torch.atan((height / 2.0) / intrinsics[..., 1, 1])
    fov_h = 2.0 * torch.atan((width / 2.0) / intrinsics[..., 0, 0])
    return torch.cat([t, q, fov_v[..., None], fov_h[..., None]], dim=-1)


def encoding_to_extrinsics_intrinsics(enc: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """9-D encoding (..., 9) -> (world-to-camera (..., 4, 4), K (..., 3, 3), principal point centred)."""
    _check_last(enc, 9, "camera encoding")
    t = enc[..., :3]
    R = quaternion_xyzw_to_matrix(enc[..., 3:7])
    fov_v, fov_h = enc[..., 7], enc[..., 8]
    fy = (height / 2.0) / torch.tan(fov_v / 2.0)
    fx = (width / 2.0) / torch.tan(fov_h / 2.0)
    batch = enc.shape[:-1]
    E = torch.zeros(*batch, 4, 4, dtype=enc.dtype, device=enc.device)
    E[..., :3, :3] = R
    E[..., :3, 3] = t
    E[..., 3, 3] = 1.0
    K = torch.zeros(*batch, 3, 3, dtype=enc.dtype, device=enc.device)
    K[..., 0, 0] = fx
    K[..., 1, 1] = fy
    K[..., 0, 2] = (width - 1) / 2.0
    K[..., 1, 2] = (height - 1) / 2.0
    K[..., 2, 2] = 1.0
    return E, K
