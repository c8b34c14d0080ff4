"""uq4r.geometry.pnp: Gauss-Newton PnP from the identity, and RANSAC around it."""

from __future__ import annotations

import pytest
import torch

from uq4r.geometry import quaternion_xyzw_to_matrix
from uq4r.geometry.lie import se3_exp
from uq4r.geometry.pnp import gauss_newton_pnp, ransac_pnp


def _scene(B: int = 3, N: int = 200, seed: int = 0):
    """Points 2-5 m in front of view 0, three small camera motions, their exact pixels in a 112 px camera."""
    g = torch.Generator().manual_seed(seed)
    X = torch.cat([torch.rand(B, N, 2, generator=g) * 4 - 2, torch.rand(B, N, 1, generator=g) * 3 + 2], -1).double()
    w = torch.tensor([[0.0, 0.05, 0.01], [0.02, -0.03, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)[:B]
    r = torch.tensor([[0.2, 0.0, 0.05], [0.0, 0.0, 0.3], [0.0, 0.0, 0.0]], dtype=torch.float64)[:B]
    q, t = se3_exp(w, r)
    E = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    E[:, :3, :3], E[:, :3, 3] = quaternion_xyzw_to_matrix(q), t
    K = torch.tensor([[100.0, 0, 55.5], [0, 100.0, 55.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    P = (E[:, None, :3, :3] @ X[..., None])[..., 0] + E[:, None, :3, 3]
    x = torch.stack([100 * P[..., 0] / P[..., 2] + 55.5, 100 * P[..., 1] / P[..., 2] + 55.5], -1)
    return X, x, K, E, g


def _angle_deg(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    d = A[..., :3, :3].transpose(-1, -2) @ B[..., :3, :3]
    return torch.rad2deg(torch.acos(((d.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def test_gauss_newton_is_exact_on_exact_pixels():
    X, x, K, E, _ = _scene()
    est = gauss_newton_pnp(X, x, K, torch.ones(X.shape[:2], dtype=torch.float64))
    assert torch.allclose(est, E, atol=1e-8)


def test_ransac_leaves_out_gross_outliers_and_invalid_points():
    X, x, K, E, g = _scene(seed=1)
    x = x + 0.3 * torch.randn(x.shape, generator=g, dtype=torch.float64)
    x[:, :60] += torch.rand(3, 60, 2, generator=g, dtype=torch.float64) * 40 - 20  # 30 % moved: objects
    w = torch.ones(X.shape[:2], dtype=torch.float64)
    w[:, 190:] = 0.0
    X[:, 190:] = float("nan")  # invalid points: zero weight and NaN
    est, keep = ransac_pnp(X, x, K, w, generator=torch.Generator().manual_seed(0))
    assert _angle_deg(est, E).max() < 0.3 and (est[:, :3, 3] - E[:, :3, 3]).norm(dim=-1).max() < 0.03
    assert keep[:, :60].sum() <= 3 and not keep[:, 190:].any()
    plain = gauss_newton_pnp(torch.nan_to_num(X), x, K, w)
    assert _angle_deg(plain, E).max() > 3 * _angle_deg(est, E).max()  # the outliers do pull a plain fit away


def test_shapes_and_too_few_points_are_named():
    X, x, K, _, _ = _scene(B=1, N=5)
    with pytest.raises(ValueError, match="at least 6 valid points"):
        ransac_pnp(X, x, K)
    with pytest.raises(ValueError, match=r"X \(B, N, 3\)"):
        ransac_pnp(X[0], x[0], K[0])
    with pytest.raises(ValueError, match=r"x \(\.\.\., N, 2\)"):
        gauss_newton_pnp(X, x[..., :1], K, torch.ones(1, 5))
