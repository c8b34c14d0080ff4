"""VGGT-style camera head: iterative refinement of per-view 9-D camera encodings.

Architecture-compatible with VGGT's ``CameraHead`` (its ``camera_head.*`` keys map onto
ours with the prefix removed). Per view, the backbone's camera token is normalized
(``token_norm``); each of ``num_iterations`` steps embeds the current raw (pre-activation)
encoding -- a learned empty encoding at the first step -- into an adaLN shift/scale/gate
that modulates the token, runs a trunk of transformer blocks that attend across the views
of a clip, and adds a predicted delta to the raw running sum. Every step's sum is
activated and returned.

Output encoding per view (``uq4r.geometry``): ``[tx, ty, tz, qx, qy, qz, qw, fov_v, fov_h]``
of the **world-to-camera** extrinsic (OpenCV axes, world = view 0's camera), quaternion
scalar last, vertical then horizontal field of view in radians.

As in VGGT, the running sum is detached before it is fed back, so each step's gradient
only flows through its own delta (the paper applies the camera loss to every step).

What the model hands out (``UniQuery4R.encode`` -> ``EncodedClip.cameras``) goes through
:func:`rebase_to_first_view`: every view's pose re-expressed with view 0's camera as the world
(``E_i E_0^-1``), so view 0's camera is the identity by construction, not only as far as the
head has learned it. The camera loss reads these rebased encodings: it compares relative poses
``E_i E_r^-1`` only, which a common right factor ``E_0^-1`` leaves unchanged, so the loss value and
its gradients are the same as on the raw encodings (tests/test_heads_camera.py holds it); the FoV
entries pass through unchanged. The head's own ``forward`` is left as VGGT's (parity tests).

FoV to focal length (:func:`encoding_to_matrices`, used by ``EncodedClip.camera_matrices``):
the FoV activation (``relu`` by default) reaches 0, where ``f = (W / 2) / tan(fov / 2)`` is
infinite, and nothing keeps it below pi. The FoV is clamped into ``[FOV_MIN, FOV_MAX]`` =
[1 deg, 170 deg] first (a focal length between ``0.0875 * W/2`` and ``114.6 * W/2`` pixels, e.g.
22 px to 28,900 px for W = 504): intrinsics are always finite and positive. Only the matrices
are clamped; the encodings (and the loss on the FoV) keep the raw activation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from uq4r import geometry
from uq4r.io.weights import strip_prefix
from uq4r.layers.activations import ACTIVATIONS, get_activation
from uq4r.layers.block import Block
from uq4r.layers.ffn import Mlp
from uq4r.registry import HEADS

__all__ = [
    "CameraHead",
    "MatchMotion",
    "activate_pose",
    "POSE_ACTS",
    "FOV_MIN",
    "FOV_MAX",
    "rebase_to_first_view",
    "encoding_to_matrices",
]

# bounds of the FoV (radians) before it becomes a focal length: finite, positive intrinsics
FOV_MIN = math.radians(1.0)
FOV_MAX = math.radians(170.0)

# VGGT's camera head accepts these activations only; they come from the shared table.
POSE_ACT_NAMES = ("linear", "relu", "exp", "inv_log")
POSE_ACTS = {name: ACTIVATIONS[name] for name in POSE_ACT_NAMES}


def _check_acts(**acts: str) -> None:
    for name, act in acts.items():
        get_activation(act, POSE_ACT_NAMES, what=name)


def activate_pose(raw: Tensor, trans_act: str = "linear", quat_act: str = "linear", fl_act: str = "relu") -> Tensor:
    """Raw encodings (..., 9) -> activated (..., 9): translation, quaternion and FoV activations."""
    if raw.shape[-1] != 9:
        raise ValueError(f"camera encodings must have last dimension 9, got shape {tuple(raw.shape)}")
    _check_acts(trans_act=trans_act, quat_act=quat_act, fl_act=fl_act)
    return torch.cat(
        [POSE_ACTS[trans_act](raw[..., :3]), POSE_ACTS[quat_act](raw[..., 3:7]), POSE_ACTS[fl_act](raw[..., 7:])],
        dim=-1,
    )


def rebase_to_first_view(enc: Tensor) -> Tensor:
    """Camera encodings (B, T, 9) -> (B, T, 9) with view 0's camera as the world: ``E_i <- E_i E_0^-1``.

    Quaternions come out unit and with ``w >= 0``; view 0 is exactly ``t = 0, q = (0, 0, 0, 1)``;
    the FoV entries are unchanged. Relative poses ``E_i E_r^-1`` are the same before and after.
    """
    if enc.ndim != 3 or enc.shape[-1] != 9:
        raise ValueError(f"camera encodings must be (B, T, 9), got shape {tuple(enc.shape)}")
    t, q, fov = enc[..., :3], enc[..., 3:7], enc[..., 7:]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    conj0 = q[:, :1] * q.new_tensor([-1.0, -1.0, -1.0, 1.0])
    q_rel = geometry.quaternion_multiply_xyzw(q, conj0)  # R_i R_0^T
    q_rel = torch.where(q_rel[..., 3:] < 0, -q_rel, q_rel)
    R_rel = geometry.quaternion_xyzw_to_matrix(q_rel)  # (B, T, 3, 3)
    t_rel = t - (R_rel @ t[:, :1, :, None]).squeeze(-1)  # t_i - R_i R_0^T t_0
    ident = torch.cat([t.new_zeros(t.shape[0], 1, 3), q.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(t.shape[0], 1, 4)], -1)
    pose = torch.cat([ident, torch.cat([t_rel, q_rel], dim=-1)[:, 1:]], dim=1)
    return torch.cat([pose, fov], dim=-1)


def clamp_fov(fov: Tensor) -> Tensor:
    """FoV (...) in radians -> clamped into [FOV_MIN, FOV_MAX] (NaN stays NaN)."""
    return fov.clamp(FOV_MIN, FOV_MAX)


def encoding_to_matrices(enc: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Encodings (..., 9) -> (world-to-camera (..., 4, 4), K (..., 3, 3)), the FoV clamped first (finite K)."""
    if enc.shape[-1] != 9:
        raise ValueError(f"camera encodings must have last dimension 9, got shape {tuple(enc.shape)}")
    return geometry.encoding_to_extrinsics_intrinsics(
        torch.cat([enc[..., :7], clamp_fov(enc[..., 7:])], -1), height, width
    )


class MatchMotion(nn.Module):
    """Matching keys (B, T, h, w, c) of every view -> (B, T, dim_out): a summary of each view's 2D motion from view 0.

    Every cell of view 0 is soft-argmax matched in view t over the whole view (cosine logits times
    the matcher's temperature); the displacement field and each match's peak probability are
    average-pooled to a ``grid`` x ``grid`` layout and an MLP maps them to the camera token's width.
    The camera token then sees the correspondence the matcher is trained for (a shift for a pan,
    an expansion for a dolly, parallax for an orbit). The last layer starts at zero: the head
    starts as it is without it.
    """

    def __init__(self, dim_out: int, grid: int = 8, hidden: int = 128) -> None:
        super().__init__()
        if int(grid) < 1 or int(hidden) < 1:
            raise ValueError(f"camera_head.match_motion: grid and hidden must be >= 1, got {grid}, {hidden}")
        self.grid = int(grid)
        c = 3 * self.grid * self.grid
        self.mlp = nn.Sequential(nn.LayerNorm(c), nn.Linear(c, int(hidden)), nn.GELU(), nn.Linear(int(hidden), dim_out))
        last = self.mlp[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, keys: Tensor, scale: Tensor | float) -> Tensor:
        """keys (B, T, h, w, c) unit matching keys, scale () logit temperature -> (B, T, dim_out)."""
        if keys.ndim != 5:
            raise ValueError(f"match_motion keys must be (B, T, h, w, c), got shape {tuple(keys.shape)}")
        from uq4r.decoders.position import token_centres

        B, T, h, w, c = keys.shape
        k = keys.reshape(B, T, h * w, c).float()
        p = (scale * (k[:, :1] @ k.transpose(-1, -2))).softmax(-1)  # [b, t, i, j]: view-0 cell i in view-t cell j
        centres = token_centres(h, w, device=keys.device)  # (N, 2)
        disp = p @ centres - centres  # (B, T, N, 2)
        feat = torch.cat([disp, p.amax(-1, keepdim=True)], -1).reshape(B * T, h, w, 3).permute(0, 3, 1, 2)
        pooled = nn.functional.adaptive_avg_pool2d(feat, self.grid).reshape(B, T, -1)
        return self.mlp(pooled).to(keys.dtype)


@HEADS.register("camera", test_config={"dim_in": 32, "trunk_depth": 1, "num_heads": 2})
class CameraHead(nn.Module):
    """Camera tokens (B, T, C) -> ``num_iterations`` x (B, T, 9) refined camera encodings."""

    target_dim = 9

    def __init__(
        self,
        dim_in: int,
        trunk_depth: int = 4,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        trans_act: str = "linear",
        quat_act: str = "linear",
        fl_act: str = "relu",
        num_iterations: int = 4,
        pose_encoding_type: str = "absT_quaR_FoV",
        match_motion: Mapping[str, int] | None = None,
    ) -> None:
        super().__init__()
        if pose_encoding_type != "absT_quaR_FoV":
            raise ValueError(f"only the 'absT_quaR_FoV' pose encoding is supported, got '{pose_encoding_type}'")
        if num_iterations < 1:
            raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
        _check_acts(trans_act=trans_act, quat_act=quat_act, fl_act=fl_act)
        if dim_in % num_heads:
            raise ValueError(f"dim_in {dim_in} is not divisible by num_heads {num_heads}")
        self.dim_in = dim_in
        self.num_iterations = num_iterations
        self.acts = (trans_act, quat_act, fl_act)
        self.trunk = nn.Sequential(
            *[Block(dim_in, num_heads, mlp_ratio, init_values=init_values) for _ in range(trunk_depth)]
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.embed_pose = nn.Linear(self.target_dim, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, self.target_dim)
        # off by default (VGGT's head); {grid, hidden}: the matcher's view-0 -> view-t motion joins the token
        self.match_motion = MatchMotion(dim_in, **dict(match_motion)) if match_motion else None

    @staticmethod
    def checkpoint_filter_fn(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """VGGT checkpoint -> our keys: strips ``camera_head.`` and drops the rest; our own layout passes."""
        if any(k.startswith("camera_head.") for k in sd):
            return strip_prefix(sd, "camera_head.")
        return dict(sd)

    def example_inputs(self, batch_size: int = 1) -> tuple[Tensor]:
        """Random camera tokens (batch_size, 3, dim_in)."""
        return (torch.randn(batch_size, 3, self.dim_in, device=self.embed_pose.weight.device),)

    def forward(
        self,
        camera_tokens: Tensor,
        num_iterations: int | None = None,
        match_keys: Tensor | None = None,
        match_scale: Tensor | float = 10.0,
    ) -> list[Tensor]:
        """camera_tokens (B, T, C) (un-normalized) [, match_keys (B, T, h, w, c)] -> ``num_iterations`` x (B, T, 9)."""
        if camera_tokens.ndim != 3 or camera_tokens.shape[-1] != self.dim_in:
            raise ValueError(f"camera_tokens must be (B, T, {self.dim_in}), got shape {tuple(camera_tokens.shape)}")
        if self.match_motion is not None:
            if match_keys is None:
                raise ValueError("camera_head.match_motion needs the matcher's keys: set model.matcher")
            camera_tokens = camera_tokens + self.match_motion(match_keys, match_scale)
        iters = self.num_iterations if num_iterations is None else int(num_iterations)
        if iters < 1:
            raise ValueError(f"num_iterations must be >= 1, got {iters}")
        B, T, _ = camera_tokens.shape
        tokens = self.token_norm(camera_tokens)
        normed = self.adaln_norm(tokens)
        raw: Tensor | None = None
        out: list[Tensor] = []
        for _ in range(iters):
            enc_in = self.empty_pose_tokens.expand(B, T, -1) if raw is None else raw.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(enc_in)).chunk(3, dim=-1)
            x = gate * (normed * (1 + scale) + shift) + tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
            raw = delta if raw is None else raw + delta
            out.append(activate_pose(raw, *self.acts))
        return out

    def extra_repr(self) -> str:
        return f"dim_in={self.dim_in}, num_iterations={self.num_iterations}, acts={self.acts}"
