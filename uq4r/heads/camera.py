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
its gradients are the same as on the raw encodings (tests/heads/test_heads_camera.py holds it); the FoV
entries pass through unchanged. The head's own ``forward`` is left as VGGT's (parity tests).

Small-scale options, off by default (VGGT's head; docs/cameras.md measures them):
``match_motion`` (:class:`MatchMotion`) gives the head the matcher's view-0 -> view-t displacement
field, in the camera token and / or as a direct linear pose readout composed onto every step's
output (:func:`apply_pose_change`); ``fov_prior`` replaces ``fl_act`` on the FoV by a bounded
residual around a prior FoV; ``motion_prior: constant_velocity`` projects every step's poses (relative
to view 0) onto the closest camera moving at one constant rate, ``E_k = exp(k xi)``
(:func:`constant_velocity_encoding`): the rate is still read from the images, only the shape of
the trajectory is fixed.

FoV to focal length (:func:`encoding_to_matrices`, used by ``EncodedClip.camera_matrices``):
the FoV activation (``relu`` by default) reaches 0, where ``f = (W / 2) / tan(fov / 2)`` is
infinite, and nothing keeps it below pi. The FoV is clamped into ``[FOV_MIN, FOV_MAX]`` =
[1 deg, 170 deg] first (a focal length between ``0.0875 * W/2`` and ``114.6 * W/2`` pixels, e.g.
22 px to 28,900 px for W = 504): intrinsics are always finite and positive. Only the matrices
are clamped; the encodings (and the loss on the FoV) keep the raw activation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from uq4r import geometry
from uq4r.decoders.position import token_centres
from uq4r.geometry.lie import constant_rate_fit
from uq4r.io.weights import strip_prefix
from uq4r.layers.activations import ACTIVATIONS, get_activation
from uq4r.layers.block import Block
from uq4r.layers.ffn import Mlp
from uq4r.registry import HEADS

__all__ = [
    "CameraHead",
    "MatchMotion",
    "apply_pose_change",
    "constant_velocity_encoding",
    "MOTION_PRIORS",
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

# ``camera_head.match_motion.pool`` values: how the field is pooled to its grid
MOTION_POOLS = ("mean", "median")

# ``camera_head.motion_prior`` values (null: none, VGGT's head)
MOTION_PRIORS = ("constant_velocity",)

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

    Every cell of view 0 is soft-argmax matched in view t (cosine logits times the matcher's
    temperature), over the whole view or, with ``window``, over the cells at most ``window`` cells
    away in x and y (the matcher's own search window: it is trained to match there, not globally);
    the displacement field and each match's peak probability are average-pooled to a ``grid`` x
    ``grid`` layout (:meth:`features`). ``token``: an MLP maps them to the camera token's width,
    so the camera token sees the correspondence the matcher is trained for (a shift for a pan, an
    expansion for a dolly, parallax for an orbit). ``readout``: a linear map of the same features
    regresses each view's pose change directly (:meth:`pose`, translation and quaternion xyz), as a
    small rotation or translation moves the field linearly. ``detach`` stops the camera loss at the
    matcher's keys. ``symmetric`` averages the field with the negated field of view t matched back
    in view 0, which cancels the border's pull towards the centre; ``pool: median`` pools by the
    median, which moving objects covering under half of a region do not move (docs/cameras.md).
    Every last layer starts at zero: the head starts as it is without it.
    """

    # the pooled displacements are fractions of the image (a 3 deg pan is ~0.1); the readout sees O(1) inputs
    READOUT_GAIN = 10.0

    def __init__(
        self,
        dim_out: int,
        grid: int = 8,
        hidden: int = 128,
        window: int | None = None,
        token: bool = True,
        readout: bool = False,
        detach: bool = False,
        symmetric: bool = False,
        pool: str = "mean",
    ) -> None:
        super().__init__()
        if int(grid) < 1 or int(hidden) < 1:
            raise ValueError(f"camera_head.match_motion: grid and hidden must be >= 1, got {grid}, {hidden}")
        if pool not in MOTION_POOLS:
            raise ValueError(f"camera_head.match_motion.pool must be one of {MOTION_POOLS}, got '{pool}'")
        if window is not None and int(window) < 0:
            raise ValueError(f"camera_head.match_motion.window must be >= 0 cells or null, got {window}")
        if not (token or readout):
            raise ValueError("camera_head.match_motion: token and readout are both false: nothing reads the motion")
        self.grid = int(grid)
        self.window = None if window is None else int(window)
        self.detach = bool(detach)
        self.symmetric = bool(symmetric)
        self.pool = pool
        self._near_masks: dict[tuple[int, int, str], Tensor] = {}
        self._regions: dict[tuple[int, int, str], Tensor] = {}
        c = 3 * self.grid * self.grid
        self.mlp: nn.Sequential | None = None
        if token:
            last = nn.Linear(int(hidden), dim_out)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            self.mlp = nn.Sequential(nn.LayerNorm(c), nn.Linear(c, int(hidden)), nn.GELU(), last)
        self.readout: nn.Linear | None = None
        if readout:
            self.readout = nn.Linear(c, 6)  # no LayerNorm: it would divide out the size of the motion
            nn.init.zeros_(self.readout.weight)
            nn.init.zeros_(self.readout.bias)

    def features(self, keys: Tensor, scale: Tensor | float) -> Tensor:
        """keys (B, T, h, w, c) unit matching keys, scale () logit temperature -> pooled motion (B, T, 3 grid^2)."""
        feat = self.field(keys, scale)
        B, T, N, _ = feat.shape
        h, w = keys.shape[2:4]
        if self.pool == "median":
            # per region, the median over its cells: a moving object covering less than half of a region
            # leaves it at the camera's motion, where the mean follows the object (docs/cameras.md)
            regions = self._region_cells(h, w, keys.device)  # (grid^2, K), -1 pads a shorter region
            vals = feat[:, :, regions.clamp_min(0)]  # (B, T, grid^2, K, 3)
            vals = vals.masked_fill((regions < 0)[None, None, :, :, None], float("nan"))
            return vals.nanmedian(dim=3).values.permute(0, 1, 3, 2).reshape(B, T, -1)
        grid = feat.reshape(B * T, h, w, 3).permute(0, 3, 1, 2)
        return nn.functional.adaptive_avg_pool2d(grid, self.grid).reshape(B, T, -1)

    def field(self, keys: Tensor, scale: Tensor | float) -> Tensor:
        """keys (B, T, h, w, c), scale () -> per-cell (B, T, h*w, 3): view 0 -> view t displacement (uv), peak probability."""
        if keys.ndim != 5:
            raise ValueError(f"match_motion keys must be (B, T, h, w, c), got shape {tuple(keys.shape)}")
        if self.detach:
            keys = keys.detach()
            scale = scale.detach() if isinstance(scale, Tensor) else scale
        B, T, h, w, c = keys.shape
        k = keys.reshape(B, T, h * w, c).float()
        logits = scale * (k[:, :1] @ k.transpose(-1, -2))  # [b, t, i, j]: view-0 cell i in view-t cell j
        if self.window is not None:
            logits = logits.masked_fill(~self._near(h, w, keys.device), float("-inf"))
        p = logits.softmax(-1)
        centres = token_centres(h, w, device=keys.device)  # (N, 2)
        disp = p @ centres - centres  # (B, T, N, 2)
        peak = p.amax(-1, keepdim=True)
        if self.symmetric:
            # view t's cells matched back in view 0, negated: a window cut by the border pulls both soft-argmaxes
            # towards the image centre, so their mean keeps an expansion (a dolly) without that pull
            p_back = logits.transpose(-1, -2).softmax(-1)
            disp = 0.5 * (disp - (p_back @ centres - centres))
            peak = 0.5 * (peak + p_back.amax(-1, keepdim=True))
        return torch.cat([disp, peak], -1)

    def _region_cells(self, h: int, w: int, device: torch.device) -> Tensor:
        """(grid^2, K) flat cell indices of each pooling region (adaptive pooling's bounds), -1 padded; built once."""
        key = (h, w, str(device))
        if key not in self._regions:
            g = self.grid

            def bounds(n: int) -> list[tuple[int, int]]:
                return [((i * n) // g, -((-(i + 1) * n) // g)) for i in range(g)]

            cells = [
                [r * w + c for r in range(r0, r1) for c in range(c0, c1)]
                for r0, r1 in bounds(h)
                for c0, c1 in bounds(w)
            ]
            K = max(len(c) for c in cells)
            self._regions[key] = torch.tensor([c + [-1] * (K - len(c)) for c in cells], device=device)
        return self._regions[key]

    def _near(self, h: int, w: int, device: torch.device) -> Tensor:
        """(h*w, h*w) bool: cell j within ``window`` cells of cell i in x and y; built once per grid and device."""
        key = (h, w, str(device))
        if key not in self._near_masks:
            assert self.window is not None  # only called with a window
            yx = torch.stack(torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij"), -1).reshape(-1, 2)
            self._near_masks[key] = ((yx[:, None] - yx[None]).abs().amax(-1) <= self.window).to(device)
        return self._near_masks[key]

    def token(self, pooled: Tensor) -> Tensor:
        """pooled (B, T, 3 grid^2) -> camera-token addition (B, T, dim_out) (zero without ``token``)."""
        return self.mlp(pooled) if self.mlp is not None else pooled.new_zeros(())

    def pose(self, pooled: Tensor) -> Tensor | None:
        """pooled (B, T, 3 grid^2) -> pose change (B, T, 6): translation, quaternion xyz (None without ``readout``)."""
        if self.readout is None:
            return None
        disp, peak = pooled.reshape(*pooled.shape[:2], 3, -1).split([2, 1], dim=2)
        x = torch.cat([disp * self.READOUT_GAIN, peak], dim=2).reshape(pooled.shape)
        return self.readout(x)

    def forward(self, keys: Tensor, scale: Tensor | float) -> Tensor:
        """keys (B, T, h, w, c) unit matching keys, scale () logit temperature -> (B, T, dim_out) token addition."""
        return self.token(self.features(keys, scale)).to(keys.dtype)


def apply_pose_change(enc: Tensor, change: Tensor) -> Tensor:
    """Encodings (B, T, 9), change (B, T, 6) translation + quaternion xyz -> (B, T, 9): ``t + dt``, ``(dq, 1) q``."""
    if change.shape != (*enc.shape[:-1], 6):
        raise ValueError(f"a pose change must be {(*enc.shape[:-1], 6)}, got shape {tuple(change.shape)}")
    dq = torch.cat([change[..., 3:], torch.ones_like(change[..., :1])], -1)
    q = geometry.quaternion_multiply_xyzw(dq, enc[..., 3:7])
    return torch.cat([enc[..., :3] + change[..., :3], q, enc[..., 7:]], -1)


def constant_velocity_encoding(enc: Tensor) -> Tensor:
    """Encodings (B, T, 9) -> (B, T, 9) rebased to view 0 and projected onto a constant-rate camera (FoV kept).

    The least-squares rate of the views' twists against their index (``uq4r.geometry.lie``); a clip
    of two views is only rebased. Gradients reach every view's pose through the fitted rate.
    """
    rebased = rebase_to_first_view(enc)
    q, t = constant_rate_fit(rebased[..., 3:7], rebased[..., :3])
    return torch.cat([t, q, rebased[..., 7:]], -1)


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
        match_motion: Mapping[str, Any] | None = None,
        fov_prior: Sequence[float] | None = None,
        motion_prior: str | None = None,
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
        # off by default (``fl_act``); [centre, half range] in degrees: FoV = centre + half range * tanh(raw),
        # a bounded residual around a prior that cannot die at 0 as relu's does
        self.fov_prior: tuple[float, float] | None = None
        if fov_prior is not None:
            if len(fov_prior) != 2 or not 0 < float(fov_prior[1]) < float(fov_prior[0]) < 180 - float(fov_prior[1]):
                raise ValueError(
                    f"camera_head.fov_prior must be [centre, half range] deg inside (0, 180), got {fov_prior}"
                )
            self.fov_prior = (math.radians(float(fov_prior[0])), math.radians(float(fov_prior[1])))
        if motion_prior is not None and motion_prior not in MOTION_PRIORS:
            raise ValueError(f"camera_head.motion_prior must be null or one of {MOTION_PRIORS}, got '{motion_prior}'")
        # off by default; a prior on the trajectory's shape, right for a short clip of a smoothly moving camera
        self.motion_prior = motion_prior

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
        change: Tensor | None = None
        if self.match_motion is not None:
            if match_keys is None:
                raise ValueError("camera_head.match_motion needs the matcher's keys: set model.matcher")
            pooled = self.match_motion.features(match_keys, match_scale)
            camera_tokens = camera_tokens + self.match_motion.token(pooled).to(camera_tokens.dtype)
            change = self.match_motion.pose(pooled)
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
            enc = self._activate(raw)
            enc = enc if change is None else apply_pose_change(enc, change.to(enc.dtype))
            out.append(constant_velocity_encoding(enc) if self.motion_prior else enc)
        return out

    def _activate(self, raw: Tensor) -> Tensor:
        """Raw (B, T, 9) -> activated (B, T, 9): ``acts``, the FoV around ``fov_prior`` when set."""
        enc = activate_pose(raw, *self.acts)
        if self.fov_prior is None:
            return enc
        centre, half = self.fov_prior
        return torch.cat([enc[..., :7], centre + half * torch.tanh(raw[..., 7:])], -1)

    def extra_repr(self) -> str:
        return (
            f"dim_in={self.dim_in}, num_iterations={self.num_iterations}, acts={self.acts}, fov_prior={self.fov_prior}, "
            f"motion_prior={self.motion_prior}"
        )
