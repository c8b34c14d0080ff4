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
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from uq4r.backbones.pretrained import strip_prefix
from uq4r.layers.activations import ACTIVATIONS, get_activation
from uq4r.layers.block import Block
from uq4r.layers.ffn import Mlp
from uq4r.registry import HEADS

__all__ = ["CameraHead", "activate_pose", "POSE_ACTS"]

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

    @staticmethod
    def checkpoint_filter_fn(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """VGGT checkpoint -> our keys: strips ``camera_head.`` and drops the rest; our own layout passes."""
        if any(k.startswith("camera_head.") for k in sd):
            return strip_prefix(sd, "camera_head.")
        return dict(sd)

    def example_inputs(self, batch_size: int = 1) -> tuple[Tensor]:
        """Random camera tokens (batch_size, 3, dim_in)."""
        return (torch.randn(batch_size, 3, self.dim_in, device=self.embed_pose.weight.device),)

    def forward(self, camera_tokens: Tensor, num_iterations: int | None = None) -> list[Tensor]:
        """camera_tokens (B, T, C) (un-normalized) -> list of ``num_iterations`` activated encodings (B, T, 9)."""
        if camera_tokens.ndim != 3 or camera_tokens.shape[-1] != self.dim_in:
            raise ValueError(f"camera_tokens must be (B, T, {self.dim_in}), got shape {tuple(camera_tokens.shape)}")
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
