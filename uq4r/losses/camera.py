"""Camera loss L_pi: relative-pose L1 averaged over reference views, every refinement step.

Following the relative-pose principle of pi^3 (paper, supplementary "Camera Head" and loss
table): for every reference view r and every other view i the world-to-camera pose of i
is re-expressed with r as the world, ``E_i E_r^-1``, for prediction and ground truth alike;
translation (weight 1) and quaternion ``(x, y, z, w)`` canonicalized to ``w >= 0`` (weight 10)
of those relative poses get an L1 loss, FoV (vertical, horizontal; weight 0.5) gets one per
view. The refinement steps are weighted ``0.6^(n-1-k)`` (0.6^3, 0.6^2, 0.6, 1 for n = 4) and
averaged. The result is invariant to any global rigid transform of the predicted cameras.

Choices where the paper is silent:
- L1 is the mean absolute difference over components (3 for translation, 4 for the
  quaternion, 2 for FoV), then the mean over ordered pairs ``r != i`` (FoV: over views).
  Pairs ``r = i`` are identities on both sides and are left out; a one-view clip only has FoV.
- Predicted quaternions are normalized, and relative rotations are composed as quaternions
  (``q_i (x) conj(q_r)``) so no matrix-to-quaternion conversion sits in the gradient path.
- Ground-truth FoV comes from the intrinsics as ``2 atan((H/2) / f)`` (geometry's encoding).

Small-scale option (off by default, the paper's L1): ``robust: huber`` replaces each component's
``|d|`` by the Huber function ``d^2 / (2 delta)`` for ``|d| < delta``, ``|d| - delta / 2`` beyond
(``huber_delta``, in the units of the clip-normalized encoding). With L1, half of the clips having
no translation (pans, static cameras) and half no rotation (dollies, static cameras) pin the
conditional median -- L1's optimum -- at "no motion" until the model tells motions apart with
confidence; the quadratic zone makes the optimum the conditional mean, which leaves zero as soon
as the images say anything about the motion (docs/cameras.md).

Small-scale option (off by default): ``direction_weight`` > 0 adds a part on the *direction* of each
pair's relative translation, ``1 - t_pred . t_true / (|t_pred|_eps |t_true|)`` with
``|t|_eps = sqrt(|t|^2 + direction_eps^2)``, over the pairs whose true translation is longer than
``direction_eps`` (none on a pan or a static camera). After the clip normalization a dolly moves by
0.01-0.05 per view, so the Huber / L1 parts ask little of it; this part is scale-free, as AUC's
translation error is (its sign counts here, which the metric ignores).

Small-scale option (off by default): ``pixel_weight`` > 0 adds a reprojection part in pixels
(:func:`reprojection_error`): a grid of each view's pixels, lifted with the true depth, moved by the
predicted and by the true relative pose and projected with the true intrinsics. Its units put a
rotation and a translation on the scale of the image motion they cause (a 3 deg pan is ~5 px at
112 px; a translation counts in proportion to the inverse depth it is seen at), where the
clip-normalized encoding makes both 0.01-0.05. Set ``translation_weight`` / ``rotation_weight`` to
0 for the pixel part alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor

from uq4r.contracts import Requirement
from uq4r.geometry import extrinsics_intrinsics_to_encoding, quaternion_multiply_xyzw, quaternion_xyzw_to_matrix
from uq4r.losses.base import LossTerm, LossValue, image_size, masked_mean, require
from uq4r.registry import LOSSES

__all__ = [
    "CameraLoss",
    "quaternion_multiply_xyzw",
    "relative_poses",
    "camera_step_loss",
    "component_error",
    "reprojection_error",
    "direction_error",
    "PixelTargets",
]


def _canonical(q: Tensor) -> Tensor:
    """Flip quaternions (..., 4) to w >= 0."""
    return torch.where(q[..., 3:] < 0, -q, q)


def relative_poses(t: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """World-to-camera t (B, T, 3), unit q (B, T, 4) -> relative (t (B, R, T, 3), canonical q (B, R, T, 4)).

    Entry [b, r, i] is view i's world-to-camera pose with view r's camera as the world.
    """
    if t.ndim != 3 or t.shape[-1] != 3 or q.shape != (*t.shape[:2], 4):
        raise ValueError(f"t must be (B, T, 3) and q (B, T, 4), got {tuple(t.shape)}, {tuple(q.shape)}")
    conj = q * q.new_tensor([-1.0, -1.0, -1.0, 1.0])
    q_rel = quaternion_multiply_xyzw(q[:, None, :, :], conj[:, :, None, :])  # [b, r, i] = q_i (x) q_r^-1
    R_rel = quaternion_xyzw_to_matrix(q_rel)  # (B, R, T, 3, 3)
    t_rel = t[:, None, :, :] - (R_rel @ t[:, :, None, :, None]).squeeze(-1)
    return t_rel, _canonical(q_rel)


ROBUST_KINDS = ("l1", "huber")


def component_error(diff: Tensor, robust: str = "l1", delta: float = 0.05) -> Tensor:
    """Per-component error of differences (...) -> (...): ``|d|`` (l1) or Huber with threshold ``delta``."""
    if robust == "l1":
        return diff.abs()
    if robust != "huber":
        raise ValueError(f"loss.terms.camera.robust must be one of {ROBUST_KINDS}, got {robust!r}")
    if not delta > 0:
        raise ValueError(f"loss.terms.camera.huber_delta must be > 0, got {delta}")
    a = diff.abs()
    return torch.where(a < delta, 0.5 * a * a / delta, a - 0.5 * delta)


class PixelTargets(NamedTuple):
    """What the pixel-space pose part needs: view depths (B, T, H, W), validity, intrinsics (B, T, 3, 3)."""

    depth: Tensor
    valid: Tensor
    K: Tensor
    stride: int = 8
    delta: float = 2.0


def reprojection_error(pt: Tensor, pq: Tensor, gt_t: Tensor, gt_q: Tensor, px: PixelTargets, pairs: Tensor) -> Tensor:
    """Relative poses (B, R, T, 3) / (B, R, T, 4), pred and true -> (B,): mean Huber pixel error of reprojection.

    A stride-``px.stride`` grid of every view r's pixels is lifted with r's true depth and moved into
    view i by the predicted and by the true relative pose ``E_i E_r^-1``; both are projected with
    view i's true intrinsics and compared per pixel coordinate (Huber, ``px.delta`` pixels), over
    valid depths in front of both cameras and the ordered pairs ``pairs`` (B, R, T).
    """
    B, T, H, W = px.depth.shape
    s = int(px.stride)
    ys = torch.arange(s // 2, H, s, device=pt.device)
    xs = torch.arange(s // 2, W, s, device=pt.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    d = px.depth[:, :, gy, gx].flatten(2).float()  # (B, R, P)
    ok = px.valid[:, :, gy, gx].flatten(2) & torch.isfinite(d) & (d > 0)
    K = px.K.float()
    rays = torch.stack(
        [
            (gx.flatten().float()[None, None] - K[..., 0, 2:3]) / K[..., 0, 0:1],
            (gy.flatten().float()[None, None] - K[..., 1, 2:3]) / K[..., 1, 1:2],
            torch.ones(B, T, gx.numel(), device=pt.device),
        ],
        -1,
    )  # (B, R, P, 3)
    X = torch.where(ok[..., None], rays * d[..., None], rays)  # invalid depths are masked below

    def to_pixels(t: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
        R = quaternion_xyzw_to_matrix(q)  # (B, R, T, 3, 3)
        Y = torch.einsum("brtij,brpj->brtpi", R, X) + t[:, :, :, None, :]  # (B, R, T, P, 3)
        z = Y[..., 2]
        zc = z.clamp_min(1e-2)  # a predicted point behind view i: a large, finite error
        Ki = K[:, None, :, None]  # view i's intrinsics, (B, 1, T, 1, 3, 3)
        u = Ki[..., 0, 0] * Y[..., 0] / zc + Ki[..., 0, 2]
        v = Ki[..., 1, 1] * Y[..., 1] / zc + Ki[..., 1, 2]
        return torch.stack([u, v], -1), z

    uv_p, _ = to_pixels(pt, pq)
    with torch.no_grad():
        uv_g, z_g = to_pixels(gt_t, gt_q)
    mask = ok[:, :, None, :] & (z_g > 1e-2) & pairs[..., None]  # (B, R, T, P)
    e = component_error(uv_p - uv_g, "huber", float(px.delta)).mean(-1)
    return masked_mean(e, mask, dim=(1, 2, 3))


def camera_step_loss(
    pred: Tensor,
    gt_t: Tensor,
    gt_q: Tensor,
    gt_fov: Tensor,
    weights: tuple[float, float, float] = (1.0, 10.0, 0.5),
    robust: str = "l1",
    huber_delta: float = 0.05,
    pixels: PixelTargets | None = None,
    pixel_weight: float = 0.0,
    direction_weight: float = 0.0,
    direction_eps: float = 0.005,
) -> tuple[Tensor, dict[str, Tensor]]:
    """pred (B, T, 9) encodings; gt_t (B, T, 3), gt_q (B, T, 4) unit, gt_fov (B, T, 2) -> (loss (B,), parts (B,) each).

    With ``pixels`` and ``pixel_weight`` > 0 a reprojection part (:func:`reprojection_error`, pixels) joins;
    with ``direction_weight`` > 0 a translation-direction part (:func:`direction_error`).
    """
    if pred.ndim != 3 or pred.shape[-1] != 9:
        raise ValueError(f"predicted cameras must be (B, T, 9), got {tuple(pred.shape)}")

    def err(d: Tensor) -> Tensor:
        return component_error(d, robust, huber_delta)

    B, T = pred.shape[:2]
    q = pred[..., 3:7]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    pt, pq = relative_poses(pred[..., :3], q)
    gt_t_rel, gt_q_rel = relative_poses(gt_t, gt_q)
    pairs = ~torch.eye(T, dtype=torch.bool, device=pred.device)[None].expand(B, T, T)
    l_t = masked_mean(err(pt - gt_t_rel).mean(-1), pairs, dim=(1, 2)) if T > 1 else pred.new_zeros(B)
    l_q = masked_mean(err(pq - gt_q_rel).mean(-1), pairs, dim=(1, 2)) if T > 1 else pred.new_zeros(B)
    l_f = err(pred[..., 7:9] - gt_fov).mean(dim=(1, 2))
    loss = weights[0] * l_t + weights[1] * l_q + weights[2] * l_f
    parts = {"translation": l_t, "rotation": l_q, "fov": l_f}
    if pixels is not None and pixel_weight > 0 and T > 1:
        parts["pixels"] = reprojection_error(pt, pq, gt_t_rel, gt_q_rel, pixels, pairs)
        loss = loss + pixel_weight * parts["pixels"]
    if direction_weight > 0 and T > 1:
        parts["direction"] = direction_error(pt, gt_t_rel, pairs, direction_eps)
        loss = loss + direction_weight * parts["direction"]
    return loss, parts


def direction_error(pt: Tensor, gt_t: Tensor, pairs: Tensor, eps: float = 0.005) -> Tensor:
    """Relative translations pt, gt_t (B, R, T, 3), pairs (B, R, T) -> (B,) mean 1 - cosine over moving pairs.

    Pairs whose true translation is at most ``eps`` long are left out (a clip with none scores 0);
    ``eps`` also softens the predicted length, so a near-zero prediction gets a bounded gradient.
    """
    g_len = gt_t.norm(dim=-1)
    cos = (pt * gt_t).sum(-1) / ((pt.pow(2).sum(-1) + eps**2).sqrt() * g_len.clamp_min(1e-12))
    mask = pairs & (g_len > eps)
    return masked_mean(1.0 - cos, mask, dim=(1, 2))


@LOSSES.register("camera", test_config={})
class CameraLoss(LossTerm):
    """L_pi: pi^3-style relative-pose L1 on translation / quaternion / FoV over refinement steps."""

    requires_batch: tuple[str, ...] = ("extrinsics", "intrinsics")

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        translation_weight: float = 1.0,
        rotation_weight: float = 10.0,
        fov_weight: float = 0.5,
        step_gamma: float = 0.6,
        robust: str = "l1",
        huber_delta: float = 0.05,
        pixel_weight: float = 0.0,
        pixel_stride: int = 8,
        pixel_delta: float = 2.0,
        direction_weight: float = 0.0,
        direction_eps: float = 0.005,
    ) -> None:
        super().__init__(weight, overrides)
        if float(direction_weight) < 0 or not float(direction_eps) > 0:
            raise ValueError(
                f"loss.terms.camera: direction_weight must be >= 0 and direction_eps > 0, got {direction_weight}, "
                f"{direction_eps}"
            )
        self.direction_weight, self.direction_eps = float(direction_weight), float(direction_eps)
        self.part_weights = (float(translation_weight), float(rotation_weight), float(fov_weight))
        self.step_gamma = float(step_gamma)
        component_error(torch.zeros(1), str(robust), float(huber_delta))  # bad values fail at build time
        self.robust, self.huber_delta = str(robust), float(huber_delta)
        if float(pixel_weight) < 0 or int(pixel_stride) < 1 or not float(pixel_delta) > 0:
            raise ValueError(
                "loss.terms.camera: pixel_weight must be >= 0, pixel_stride >= 1 and pixel_delta > 0, got "
                f"{pixel_weight}, {pixel_stride}, {pixel_delta}"
            )
        self.pixel_weight, self.pixel_stride, self.pixel_delta = (
            float(pixel_weight),
            int(pixel_stride),
            float(pixel_delta),
        )
        if self.pixel_weight > 0:  # the reprojection part lifts pixels with the true depth
            self.requires_batch = (*type(self).requires_batch, "depth", "depth_valid")

    def requirements(self) -> list[Requirement]:
        """enc.cameras: one (B, T, 9) encoding per refinement step, from model.camera_head."""
        return [Requirement("cameras", ("B", "T", 9), "camera_head", "{name: camera}", source="camera")]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """enc.cameras: n x (B, T, 9); batch extrinsics (B, T, 4, 4) w2c, intrinsics (B, T, 3, 3) -> LossValue."""
        cameras = list(getattr(enc, "cameras", None) or [])
        if not cameras:
            raise KeyError("camera loss needs enc.cameras, but the model has no camera head (drop the term with null)")
        B, T = cameras[0].shape[:2]
        ext = require(batch, "extrinsics", (B, T, 4, 4)).float()
        K = require(batch, "intrinsics", (B, T, 3, 3)).float()
        H, W = image_size(enc, batch)
        with torch.no_grad():
            gt = extrinsics_intrinsics_to_encoding(ext, K, H, W)
        gt_t, gt_q, gt_fov = gt[..., :3], gt[..., 3:7], gt[..., 7:9]
        pixels = None
        if self.pixel_weight > 0:
            depth = require(batch, "depth", (B, T, H, W))
            valid = require(batch, "depth_valid", (B, T, H, W), torch.bool)
            pixels = PixelTargets(depth, valid, K, self.pixel_stride, self.pixel_delta)
        n = len(cameras)
        total = ext.new_zeros(B)
        parts_last: dict[str, Tensor] = {}
        for k, cam in enumerate(cameras):  # n refinement steps (4), not a loop over data
            if cam.shape != (B, T, 9):
                raise ValueError(f"camera step {k} must be (B, T, 9) = ({B}, {T}, 9), got {tuple(cam.shape)}")
            loss_k, parts = camera_step_loss(
                cam.float(),
                gt_t,
                gt_q,
                gt_fov,
                self.part_weights,
                self.robust,
                self.huber_delta,
                pixels,
                self.pixel_weight,
                self.direction_weight,
                self.direction_eps,
            )
            total = total + self.step_gamma ** (n - 1 - k) * loss_k
            parts_last = parts
        per_sample = total / n
        logs = {f"{name}_last": v.detach().mean() for name, v in parts_last.items()}
        return LossValue(per_sample, torch.ones(B, dtype=torch.bool, device=per_sample.device), logs)
