"""Camera pose from 3D points and their 2D images (PnP): batched Gauss-Newton inside RANSAC.

Points are given in a reference camera (view 0 = the world, docs/conventions.md), their images
in pixels of the camera being solved; the result is its world-to-camera extrinsic. The solver
starts from the identity, which suits the short baselines of a video clip (a few degrees and a
fraction of the scene depth between views); ``iterations`` Gauss-Newton steps with a small
Levenberg damping make it converge from there. Everything is batched over items, hypotheses and
points; the only loops are over Gauss-Newton iterations.
"""

from __future__ import annotations

import torch
from torch import Tensor

from uq4r.geometry import quaternion_xyzw_to_matrix
from uq4r.geometry.lie import so3_exp

__all__ = ["gauss_newton_pnp", "ransac_pnp"]


def _project(P: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Camera points (..., N, 3), K (..., 3, 3) -> pixels (..., N, 2), depth (..., N) clamped positive."""
    z = P[..., 2].clamp_min(1e-6)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    return torch.stack([fx * P[..., 0] / z + cx, fy * P[..., 1] / z + cy], -1), z


def gauss_newton_pnp(
    X: Tensor, x: Tensor, K: Tensor, weight: Tensor, iterations: int = 8, init: Tensor | None = None
) -> Tensor:
    """Weighted PnP: X (..., N, 3) reference points, x (..., N, 2) pixels, K (..., 3, 3), weight (..., N) -> (..., 4, 4).

    Minimizes sum w |pi(K (R X + t)) - x|^2 by Gauss-Newton on a left perturbation
    ``(R, t) <- (exp(dw) R, exp(dw) t + dt)``, from the identity (or ``init`` (..., 4, 4)).
    """
    if X.shape[-1] != 3 or x.shape[-1] != 2 or X.shape[:-1] != x.shape[:-1] or weight.shape != X.shape[:-1]:
        raise ValueError(
            f"need X (..., N, 3), x (..., N, 2), weight (..., N); got {tuple(X.shape)}, {tuple(x.shape)}, "
            f"{tuple(weight.shape)}"
        )
    batch = X.shape[:-2]
    E = torch.eye(4, dtype=X.dtype, device=X.device).expand(*batch, 4, 4).clone() if init is None else init.clone()
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    for _ in range(int(iterations)):
        P = (E[..., None, :3, :3] @ X[..., None])[..., 0] + E[..., None, :3, 3]  # (..., N, 3)
        uv, z = _project(P, K)
        r = (uv - x).reshape(*batch, -1)  # (..., 2N)
        X_, Y_ = P[..., 0], P[..., 1]
        zero = torch.zeros_like(z)
        # d pi / d P (..., N, 2, 3) and d P / d (dw, dt) = [-[P]x, I] (..., N, 3, 6)
        dpi = torch.stack(
            [torch.stack([fx / z, zero, -fx * X_ / z**2], -1), torch.stack([zero, fy / z, -fy * Y_ / z**2], -1)], -2
        )
        Z_ = P[..., 2]
        neg_hat = torch.stack(
            [
                torch.stack([zero, Z_, -Y_], -1),
                torch.stack([-Z_, zero, X_], -1),
                torch.stack([Y_, -X_, zero], -1),
            ],
            -2,
        )
        eye = torch.eye(3, dtype=X.dtype, device=X.device).expand_as(neg_hat)
        J = (dpi @ torch.cat([neg_hat, eye], -1)).reshape(*batch, -1, 6)  # (..., 2N, 6)
        w = weight.repeat_interleave(2, dim=-1)  # (..., 2N)
        JtW = J.transpose(-1, -2) * w[..., None, :]
        A = JtW @ J
        damp = 1e-6 * A.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-12)
        A = A + damp[..., None, None] * torch.eye(6, dtype=X.dtype, device=X.device)
        delta = torch.linalg.solve(A, -(JtW @ r[..., None]))[..., 0]  # (..., 6)
        dR = quaternion_xyzw_to_matrix(so3_exp(delta[..., :3]))
        step = torch.eye(4, dtype=X.dtype, device=X.device).expand_as(E).clone()
        step[..., :3, :3] = dR
        step[..., :3, 3] = delta[..., 3:]
        E = step @ E
    return E


def ransac_pnp(
    X: Tensor,
    x: Tensor,
    K: Tensor,
    weight: Tensor | None = None,
    hypotheses: int = 64,
    sample_size: int = 6,
    threshold_px: float = 2.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Robust PnP per item: X (B, N, 3), x (B, N, 2), K (B, 3, 3), weight (B, N) -> (poses (B, 4, 4), inliers (B, N)).

    ``hypotheses`` samples of ``sample_size`` points per item are solved at once; the one whose
    reprojection error is within ``threshold_px`` for the largest weight of points is refitted on
    those points. Points of zero weight (invalid) never enter a sample or the fit.
    """
    if X.ndim != 3 or X.shape[-1] != 3 or x.shape != (*X.shape[:2], 2) or K.shape != (X.shape[0], 3, 3):
        raise ValueError(
            f"need X (B, N, 3), x (B, N, 2), K (B, 3, 3); got {tuple(X.shape)}, {tuple(x.shape)}, {tuple(K.shape)}"
        )
    B, N, _ = X.shape
    w = torch.ones(B, N, dtype=X.dtype, device=X.device) if weight is None else weight.to(X.dtype).clamp_min(0.0)
    finite = torch.isfinite(X).all(-1) & torch.isfinite(x).all(-1) & (X[..., 2] > 0)
    w = torch.where(finite, w, torch.zeros_like(w))
    X, x = torch.nan_to_num(X), torch.nan_to_num(x)
    if bool(((w > 0).sum(-1) < sample_size).any()):
        raise ValueError(f"every item needs at least {sample_size} valid points for PnP")
    M = int(hypotheses)
    idx = torch.multinomial((w > 0).to(X.dtype).repeat_interleave(M, 0), sample_size, generator=generator)
    idx = idx.view(B, M, sample_size)
    bi = torch.arange(B, device=X.device)[:, None, None]
    ones = torch.ones(B, M, sample_size, dtype=X.dtype, device=X.device)
    hyp = gauss_newton_pnp(X[bi, idx], x[bi, idx], K[:, None].expand(B, M, 3, 3), ones)  # (B, M, 4, 4)
    P = (hyp[:, :, None, :3, :3] @ X[:, None, :, :, None])[..., 0] + hyp[:, :, None, :3, 3]
    uv, _ = _project(P, K[:, None])
    err = (uv - x[:, None]).norm(dim=-1)  # (B, M, N)
    inl = (err <= float(threshold_px)) & (w[:, None] > 0) & (P[..., 2] > 0)
    best = (inl.to(X.dtype) * w[:, None]).sum(-1).argmax(-1)
    keep = inl[torch.arange(B, device=X.device), best]
    keep = torch.where(keep.sum(-1, keepdim=True) >= sample_size, keep, w > 0)
    E = gauss_newton_pnp(X, x, K, w * keep.to(X.dtype), iterations=10, init=hyp[torch.arange(B, device=X.device), best])
    return E, keep
