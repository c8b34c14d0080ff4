"""uq4r.geometry.lie: SE(3) exp / log against the matrix exponential, and the constant-rate fit."""

from __future__ import annotations

import pytest
import torch

from uq4r.geometry import quaternion_xyzw_to_matrix
from uq4r.geometry.lie import constant_rate_fit, se3_exp, se3_log, so3_exp, so3_log


def _twist_matrix(w: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """(N, 3), (N, 3) -> (N, 4, 4) the se(3) matrix [[w]x, r; 0, 0]."""
    X = torch.zeros(w.shape[0], 4, 4, dtype=w.dtype)
    X[:, 0, 1], X[:, 0, 2], X[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    X[:, 1, 0], X[:, 2, 0], X[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    X[:, :3, 3] = r
    return X


def test_exp_is_the_matrix_exponential_and_log_inverts_it():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(64, 3, generator=g, dtype=torch.float64) * 0.8
    r = torch.randn(64, 3, generator=g, dtype=torch.float64)
    w[:8] *= 1e-5  # the small-angle series
    M = torch.linalg.matrix_exp(_twist_matrix(w, r))
    q, t = se3_exp(w, r)
    assert torch.allclose(quaternion_xyzw_to_matrix(q), M[:, :3, :3], atol=1e-10)
    assert torch.allclose(t, M[:, :3, 3], atol=1e-10)
    w2, r2 = se3_log(q, t)
    assert torch.allclose(w2, w, atol=1e-10) and torch.allclose(r2, r, atol=1e-10)
    assert torch.allclose(so3_log(-q), w, atol=1e-10)  # q and -q are the same rotation
    assert torch.allclose(so3_exp(so3_log(q)), q, atol=1e-10)


def test_gradients_are_finite_at_the_identity():
    q = torch.tensor([[[0.0, 0.0, 0.0, 1.0]] * 3], requires_grad=True)
    t = torch.zeros(1, 3, 3, requires_grad=True)
    q_fit, t_fit = constant_rate_fit(q, t)
    (q_fit.sum() + t_fit.sum()).backward()
    assert torch.isfinite(q.grad).all() and torch.isfinite(t.grad).all()
    assert torch.allclose(q_fit, q.detach()) and torch.allclose(t_fit, t.detach())


def test_constant_rate_fit_keeps_a_constant_rate_camera_and_averages_noise():
    xi_w, xi_r = torch.tensor([0.01, 0.05, -0.02]), torch.tensor([0.1, 0.0, 0.03])
    k = torch.arange(5.0)[:, None]
    q, t = se3_exp(k * xi_w, k * xi_r)
    q_fit, t_fit = constant_rate_fit(q[None], t[None])
    assert torch.allclose(q_fit[0], q, atol=1e-6) and torch.allclose(t_fit[0], t, atol=1e-6)
    # view 0 stays the identity and the fitted rate is the least-squares one: noise on one view is shared
    t_noisy = t.clone()
    t_noisy[2] += torch.tensor([0.0, 0.3, 0.0])
    _, t_fit = constant_rate_fit(q[None], t_noisy[None])
    assert torch.allclose(t_fit[0, 0], torch.zeros(3), atol=1e-7)
    err_fit, err_raw = (t_fit[0] - t).norm(dim=-1), (t_noisy - t).norm(dim=-1)
    assert err_fit.max() < err_raw.max() and err_fit[1:].min() > 0  # spread over the views, smaller at its peak


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="quaternion"):
        so3_log(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="rotation vector"):
        so3_exp(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"q \(B, T, 4\)"):
        constant_rate_fit(torch.zeros(2, 4), torch.zeros(2, 3))
