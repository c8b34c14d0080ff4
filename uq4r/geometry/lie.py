"""Rigid motions as twists: the SE(3) exponential and logarithm on (quaternion, translation) pairs.

A twist ``(omega, rho)`` (rotation vector, translation part, each (..., 3)) and a rigid motion
``x -> R x + t`` relate by ``R = exp([omega]x)``, ``t = V(omega) rho`` with
``V = I + (1 - cos th) / th^2 [omega]x + (th - sin th) / th^3 [omega]x^2``, ``th = |omega|``.
A camera moving at a constant rate has poses ``E_k = exp(k xi)`` for one twist ``xi``: that is what
:func:`constant_rate_fit` projects a trajectory onto. Quaternions are scalar-last (x, y, z, w) as
everywhere in uq4r. Every coefficient switches to its Taylor series below a small angle, and no
square root is taken at zero, so gradients are finite at the identity (a static camera).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["so3_log", "so3_exp", "se3_log", "se3_exp", "constant_rate_fit"]

_SMALL = 1e-6  # squared angle (rad^2) below which the series are used


def _check(x: Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name} must have last dimension {n}, got shape {tuple(x.shape)}")


def _hat(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) the cross-product matrix [w]x."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    return torch.stack([z, -zz, y, zz, z, -x, -y, x, z], -1).reshape(*w.shape[:-1], 3, 3)


def _angle(w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(..., 3) -> (th^2, th, small) with th computed from a clamped th^2 (finite gradient at 0)."""
    th2 = (w * w).sum(-1)
    small = th2 < _SMALL
    return th2, th2.clamp_min(_SMALL).sqrt(), small


def so3_log(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) xyzw -> rotation vectors (..., 3), angle in [0, pi] (the sign of q does not matter)."""
    _check(q, 4, "quaternion")
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q = torch.where(q[..., 3:] < 0, -q, q)
    v, w = q[..., :3], q[..., 3]
    s2 = (v * v).sum(-1)
    small = s2 < _SMALL
    s = s2.clamp_min(_SMALL).sqrt()
    # omega = 2 atan2(s, w) / s * v; series of 2 atan2(s, w) / s around s = 0 for w near 1
    coef = torch.where(small, 2.0 / w - 2.0 * s2 / (3.0 * w**3), 2.0 * torch.atan2(s, w) / s)
    return coef[..., None] * v


def so3_exp(omega: Tensor) -> Tensor:
    """Rotation vectors (..., 3) -> unit quaternions (..., 4) xyzw with w >= 0 for angles <= pi."""
    _check(omega, 3, "rotation vector")
    th2, th, small = _angle(omega)
    half_sinc = torch.where(small, 0.5 - th2 / 48.0, torch.sin(th / 2) / th)
    w = torch.where(small, 1.0 - th2 / 8.0, torch.cos(th / 2))
    return torch.cat([half_sinc[..., None] * omega, w[..., None]], -1)


def _v_coefficients(omega: Tensor) -> tuple[Tensor, Tensor]:
    """(a, b) of V = I + a W + b W^2, W = [omega]x."""
    th2, th, small = _angle(omega)
    a = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / th2.clamp_min(_SMALL))
    b = torch.where(small, 1.0 / 6.0 - th2 / 120.0, (th - torch.sin(th)) / (th2.clamp_min(_SMALL) * th))
    return a, b


def _v_inverse_coefficient(omega: Tensor) -> Tensor:
    """c of V^-1 = I - W / 2 + c W^2, W = [omega]x."""
    th2, th, small = _angle(omega)
    c_exact = (1.0 - th * torch.sin(th) / (2.0 * (1.0 - torch.cos(th)).clamp_min(1e-12))) / th2.clamp_min(_SMALL)
    return torch.where(small, 1.0 / 12.0 + th2 / 720.0, c_exact)


def se3_log(q: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Rigid motions as (quaternion (..., 4), translation (..., 3)) -> twists (omega (..., 3), rho (..., 3))."""
    _check(t, 3, "translation")
    omega = so3_log(q)
    c = _v_inverse_coefficient(omega)
    W = _hat(omega)
    rho = t - 0.5 * (W @ t[..., None]).squeeze(-1) + c[..., None] * (W @ (W @ t[..., None])).squeeze(-1)
    return omega, rho


def se3_exp(omega: Tensor, rho: Tensor) -> tuple[Tensor, Tensor]:
    """Twists (omega (..., 3), rho (..., 3)) -> (quaternion (..., 4) xyzw, translation (..., 3))."""
    _check(rho, 3, "twist translation")
    a, b = _v_coefficients(omega)
    W = _hat(omega)
    Wr = (W @ rho[..., None]).squeeze(-1)
    t = rho + a[..., None] * Wr + b[..., None] * (W @ Wr[..., None]).squeeze(-1)
    return so3_exp(omega), t


def constant_rate_fit(q: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Poses relative to view 0 (q (B, T, 4), t (B, T, 3)) -> the closest constant-rate poses exp(k xi), same shapes.

    ``xi`` is the least-squares rate of the views' twists against their index k (view 0's twist
    is 0 by construction): ``xi = sum_k k log(E_k) / sum_k k^2``. View 0 comes out as the identity.
    """
    if q.ndim != 3 or q.shape[-1] != 4 or t.shape != (*q.shape[:-1], 3):
        raise ValueError(f"need q (B, T, 4) and t (B, T, 3), got {tuple(q.shape)} and {tuple(t.shape)}")
    T = q.shape[1]
    k = torch.arange(T, dtype=q.dtype, device=q.device)
    omega, rho = se3_log(q, t)
    wk = (k / (k * k).sum().clamp_min(1.0))[None, :, None]  # (1, T, 1)
    rate_w, rate_r = (omega * wk).sum(1, keepdim=True), (rho * wk).sum(1, keepdim=True)
    return se3_exp(k[None, :, None] * rate_w, k[None, :, None] * rate_r)
