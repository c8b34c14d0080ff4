"""Camera rows a camera head must beat, and a pose solver any model can use in place of its head.

All poses are world(=view 0)-to-camera extrinsics (T, 4, 4) with view 0 the identity
(docs/conventions.md), so every row is scored in the same frame as the model's head.

* ``static_camera``: every view at view 0 (identity): what "no camera motion" scores.
* ``constant_velocity``: one fixed step per view, repeated (E_k = D^k), with D the mean first
  step of the *other* evaluation clips: the "one common motion" a head can learn without
  looking at the images. (The ground-truth first step repeated would be exact on the generator's
  constant-rate orbits and dollies, so it is not used.) Needs two or more clips with T >= 2.
* ``pose_from_queries``: each view's pose from the model's own query outputs: for a grid of
  pixels of view k queried with s = t = k, the point head gives the point in the world and the
  depth head (with the predicted intrinsics) the same point in camera k; a RANSAC-weighted
  Procrustes fit maps one onto the other.
* ``pose_from_correspondence``: each view's pose by PnP (RANSAC + Gauss-Newton,
  ``uq4r.geometry.pnp``): a grid of view-0 pixels lifted with the model's own view-0 depth and the
  camera head's intrinsics, against the model's own correspondences of those pixels in view k
  (s = 0, t = k). It uses the 2D output the model is best at instead of two 3D ones.
* ``pose_from_gt``: the same solver on ground-truth correspondences (ground-truth track positions
  in the world and their ground-truth depth in each view): the solver's upper reference.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from uq4r.geometry import invert_extrinsics, normalized_to_pixel, pixel_grid, pixel_to_normalized
from uq4r.geometry.pnp import ransac_pnp

__all__ = [
    "CAMERA_ESTIMATORS",
    "static_camera",
    "constant_velocity",
    "camera_step",
    "mean_step",
    "weighted_procrustes",
    "ransac_procrustes",
    "pose_from_queries",
    "pose_from_correspondence",
    "pose_from_gt",
]


def static_camera(num_views: int) -> Tensor:
    """(T, 4, 4) identity poses: every view where view 0 is."""
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    return torch.eye(4, dtype=torch.float64).repeat(int(num_views), 1, 1)


def camera_step(w2c: Tensor) -> Tensor:
    """(4, 4) the first step E_1 E_0^-1 of a trajectory of world-to-camera poses (T >= 2, 4, 4)."""
    if w2c.ndim != 3 or w2c.shape[-2:] != (4, 4) or w2c.shape[0] < 2:
        raise ValueError(f"w2c must be (T >= 2, 4, 4), got {tuple(w2c.shape)}")
    G = w2c.double()
    return G[1] @ torch.linalg.inv(G[0])


def mean_step(steps: Tensor) -> Tensor:
    """(4, 4) the mean of rigid steps (S, 4, 4): mean rotation vector and mean translation."""
    if steps.ndim != 3 or steps.shape[-2:] != (4, 4) or steps.shape[0] < 1:
        raise ValueError(f"steps must be (S >= 1, 4, 4), got {tuple(steps.shape)}")
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

    aa = rotation_matrix_to_axis_angle(steps[:, :3, :3].double()).mean(0, keepdim=True)
    out = torch.eye(4, dtype=torch.float64)
    out[:3, :3] = axis_angle_to_rotation_matrix(aa)[0]
    out[:3, 3] = steps[:, :3, 3].double().mean(0)
    return out


def constant_velocity(num_views: int, step: Tensor) -> Tensor:
    """(T, 4, 4) poses E_k = step^k (view 0 the identity): a camera that keeps one fixed motion per view."""
    if num_views < 1 or step.shape != (4, 4):
        raise ValueError(f"need num_views >= 1 and a (4, 4) step, got {num_views}, {tuple(step.shape)}")
    # repeated products: the loop is over views (a clip length), not over points
    out = [torch.eye(4, dtype=torch.float64)]
    for _ in range(int(num_views) - 1):
        out.append(step.double() @ out[-1])
    return torch.stack(out)


def weighted_procrustes(src: Tensor, dst: Tensor, weight: Tensor) -> Tensor:
    """Rigid (R, t) minimizing sum w |R src + t - dst|^2, batched: src/dst (..., N, 3), weight (..., N) -> (..., 4, 4)."""
    if src.shape != dst.shape or src.shape[-1] != 3 or weight.shape != src.shape[:-1]:
        raise ValueError(
            f"src/dst must be (...,N,3) and weight (...,N); got {tuple(src.shape)}, {tuple(dst.shape)}, "
            f"{tuple(weight.shape)}"
        )
    w = weight.double().clamp_min(0.0)
    wsum = w.sum(-1, keepdim=True).clamp_min(1e-12)
    s, d = src.double(), dst.double()
    mu_s = (w[..., None] * s).sum(-2) / wsum
    mu_d = (w[..., None] * d).sum(-2) / wsum
    cov = ((d - mu_d[..., None, :]) * w[..., None]).transpose(-1, -2) @ (s - mu_s[..., None, :])
    U, _, Vh = torch.linalg.svd(cov)
    sign = torch.sign(torch.linalg.det(U @ Vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    D = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1))
    R = U @ D @ Vh
    t = mu_d - (R @ mu_s[..., None])[..., 0]
    E = torch.zeros(*R.shape[:-2], 4, 4, dtype=torch.float64, device=R.device)
    E[..., :3, :3] = R
    E[..., :3, 3] = t
    E[..., 3, 3] = 1.0
    return E


def ransac_procrustes(
    src: Tensor,
    dst: Tensor,
    weight: Tensor | None = None,
    iterations: int = 128,
    threshold: float = 0.05,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Robust rigid fits per batch item: src/dst (B, N, 3), weight (B, N) -> (B, 4, 4) world-to-camera.

    ``iterations`` minimal 3-point hypotheses per item are solved in one batched SVD; the one with
    the largest inlier weight (residual <= ``threshold`` times the item's median distance of dst
    to its centroid) is refitted on its inliers by weighted Procrustes. Points with zero weight
    (invalid) never enter a sample.
    """
    if src.ndim != 3 or src.shape != dst.shape or src.shape[-1] != 3:
        raise ValueError(f"src and dst must both be (B, N, 3), got {tuple(src.shape)}, {tuple(dst.shape)}")
    B, N, _ = src.shape
    w = torch.ones(B, N, dtype=torch.float64) if weight is None else weight.double().clamp_min(0.0)
    if w.shape != (B, N):
        raise ValueError(f"weight must be ({B}, {N}), got {tuple(w.shape)}")
    finite = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1)
    w = torch.where(finite, w, torch.zeros_like(w))
    s = torch.nan_to_num(src.double())
    d = torch.nan_to_num(dst.double())
    if bool(((w > 0).sum(-1) < 3).any()):
        raise ValueError("every item needs at least 3 points with positive weight for a rigid fit")
    M = int(iterations)
    probs = (w > 0).double()
    idx = torch.multinomial(probs.repeat_interleave(M, 0), 3, replacement=False, generator=generator).view(B, M, 3)
    bi = torch.arange(B)[:, None, None]
    hyp = weighted_procrustes(s[bi, idx], d[bi, idx], torch.ones(B, M, 3, dtype=torch.float64))  # (B, M, 4, 4)
    pred = (hyp[:, :, None, :3, :3] @ s[:, None, :, :, None])[..., 0] + hyp[:, :, None, :3, 3]  # (B, M, N, 3)
    res = (pred - d[:, None]).norm(dim=-1)
    spread = (d - (w[..., None] * d).sum(1, keepdim=True) / w.sum(1)[:, None, None]).norm(dim=-1)
    spread = torch.where(w > 0, spread, torch.full_like(spread, float("nan"))).nanmedian(dim=1).values
    tol = (float(threshold) * spread).clamp_min(1e-9)[:, None, None]
    inl = (res <= tol) & (w[:, None] > 0)
    best = (inl.double() * w[:, None]).sum(-1).argmax(-1)  # (B,)
    keep = inl[torch.arange(B), best]
    keep = torch.where(keep.sum(-1, keepdim=True) >= 3, keep, w > 0)
    return weighted_procrustes(s, d, w * keep.double())


def _predicted_intrinsics(enc: Any, who: str) -> Tensor:
    """(T, 3, 3) float64 CPU intrinsics of item 0 from the camera head; ValueError naming ``who`` without one."""
    if not enc.cameras:
        raise ValueError(f"{who} needs intrinsics: the model has no camera head")
    return enc.camera_matrices()[1][0].double().cpu()


def _unproject(uv: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """Pixels uv (T, Q, 2), depth z (T, Q), intrinsics K (T, 3, 3) -> camera points (T, Q, 3)."""
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    x = (uv[..., 0] - cx) / fx * z
    y = (uv[..., 1] - cy) / fy * z
    return torch.stack([x, y, z], -1)


def pose_from_queries(
    model: Any, enc: Any, stride: int = 8, chunk_size: int | None = None, seed: int = 0, **ransac: Any
) -> Tensor:
    """(T, 4, 4) world-to-camera poses of item 0 of ``enc`` from the model's own point and depth queries.

    View k is queried on a pixel grid with s = t = k: the point head gives each pixel's world point,
    the depth head with the camera head's intrinsics its camera-k point (confidences as weights).
    The poses are rebased so that view 0 is the identity.
    """
    H, W = enc.image_size
    T = enc.num_views
    device = enc.targets.device
    uv = pixel_grid(H, W, int(stride), device=device)  # (P, 2) normalized pixel centres
    uv_px = normalized_to_pixel(uv, H, W).cpu()
    P = uv.shape[0]
    views = torch.arange(T, device=device).repeat_interleave(P)
    q = model.query(enc, uv.repeat(T, 1)[None], views[None], views[None], chunk_size, heads=["point", "depth"])
    world = q.require("point")[0].reshape(T, P, 3).double().cpu()
    z = q.require("depth")[0].reshape(T, P).double().cpu()
    conf = q.point_conf[0].reshape(T, P).double().cpu() if q.point_conf is not None else torch.ones(T, P)
    K = _predicted_intrinsics(enc, "pose_from_queries")
    cam = _unproject(uv_px.double()[None].expand(T, -1, -1), z, K)
    ok = torch.isfinite(cam).all(-1) & torch.isfinite(world).all(-1) & (z > 0)
    g = torch.Generator().manual_seed(int(seed))
    E = ransac_procrustes(
        world, cam, torch.where(ok, 1.0 / conf.clamp_min(1.0), torch.zeros_like(conf)), generator=g, **ransac
    )
    return E @ invert_extrinsics(E[:1])


def pose_from_correspondence(
    model: Any, enc: Any, stride: int = 8, chunk_size: int | None = None, seed: int = 0, **ransac: Any
) -> Tensor:
    """(T, 4, 4) world(= view 0)-to-camera poses of item 0 of ``enc`` by PnP on the model's own depth and correspondences.

    A grid of view-0 pixels is queried with s = 0 and t = k for every view k: the depth head gives
    their view-0 depth (lifted with view 0's predicted intrinsics to points in the world), the
    correspondence head their pixel in view k; :func:`uq4r.geometry.pnp.ransac_pnp` solves view k
    with view k's intrinsics. Correspondences that leave the image are left out. View 0 is the identity.
    """
    K = _predicted_intrinsics(enc, "pose_from_correspondence")
    H, W = enc.image_size
    T = enc.num_views
    out = torch.eye(4, dtype=torch.float64).repeat(T, 1, 1)
    if T < 2:
        return out
    device = enc.targets.device
    uv = pixel_grid(H, W, int(stride), device=device)  # (P, 2) normalized pixel centres of view 0
    P = uv.shape[0]
    # source depth does not depend on t: one query per pixel; correspondences in views 1..T-1 only
    z0 = model.query(enc, uv[None], 0, 0, chunk_size, heads=["depth"]).require("depth")[0].double().cpu()
    t = torch.arange(1, T, device=device).repeat_interleave(P)
    corr = model.query(enc, uv.repeat(T - 1, 1)[None], 0, t[None], chunk_size, heads=["corr"]).require("corr")
    target = normalized_to_pixel(corr[0].reshape(T - 1, P, 2).float(), H, W).double().cpu()
    X = _unproject(normalized_to_pixel(uv, H, W).double().cpu()[None], z0[None], K[:1])[0]  # (P, 3) in view 0
    inside = (target[..., 0] >= -0.5) & (target[..., 0] <= W - 0.5) & (target[..., 1] >= -0.5)
    inside &= target[..., 1] <= H - 0.5
    ok = inside & (z0 > 0)[None] & torch.isfinite(target).all(-1)
    g = torch.Generator().manual_seed(int(seed))
    E, _ = ransac_pnp(X.expand(T - 1, P, 3), target, K[1:], ok.double(), generator=g, **ransac)
    out[1:] = E
    return out


def pose_from_gt(clip: dict[str, Any], seed: int = 0, **ransac: Any) -> Tensor:
    """(T, 4, 4) poses from ground-truth correspondences of an evaluation clip (its tracks and depth maps).

    For each view k the visible tracks' world positions at time k (``trajectories``) are matched to
    the same points in camera k, from their ground-truth pixel and the ground-truth depth map there.
    """
    X = clip["trajectories"].double()  # (T, N, 3)
    E, K = clip["extrinsics"].double(), clip["intrinsics"].double()
    depth = clip["depth"].double()
    T, _, H, W = clip["images"].shape
    cam_true = (E[:, None, :3, :3] @ X[..., None])[..., 0] + E[:, None, :3, 3]
    uvw = (K[:, None] @ cam_true[..., None])[..., 0]
    uv = uvw[..., :2] / uvw[..., 2:].clamp_min(1e-9)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1) & (uvw[..., 2] > 0)
    grid = pixel_to_normalized(uv, H, W)[:, :, None]  # (T, N, 1, 2)
    valid = clip.get("depth_valid", depth > 0).double()
    # bilinear depth at the sub-pixel track position; a tap on invalid depth (sky, edge) voids the point
    z = F.grid_sample(depth[:, None], grid, mode="bilinear", align_corners=False)[:, 0, :, 0]
    full = F.grid_sample(valid[:, None], grid, mode="bilinear", align_corners=False)[:, 0, :, 0] > 0.999
    vis = clip.get("track_visible", torch.ones(X.shape[:2], dtype=torch.bool)).bool()
    ok = inside & vis & full & (z > 0)
    cam = _unproject(uv, z, K)
    g = torch.Generator().manual_seed(int(seed))
    Ehat = ransac_procrustes(X, cam, ok.double(), generator=g, **ransac)
    return Ehat @ invert_extrinsics(Ehat[:1])


# name -> what the estimator needs; the evaluation rows call them by these names
CAMERA_ESTIMATORS: dict[str, Callable[..., Tensor]] = {
    "static_camera": static_camera,
    "constant_velocity": constant_velocity,
    "pose_from_queries": pose_from_queries,
    "pose_from_correspondence": pose_from_correspondence,
    "pose_from_gt": pose_from_gt,
}
