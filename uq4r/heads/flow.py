"""Scene-flow parameterizations (FLOW_PARAMS) and the flow head that uses one."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from uq4r.contracts import ContractError, FlowParam, QueryHead, Shape
from uq4r.heads.mlp import mlp2
from uq4r.registry import FLOW_PARAMS, HEADS

__all__ = ["DirMagFlow", "CartesianFlow", "FlowHead", "FlowFromDepthCue"]


@FLOW_PARAMS.register("dir_mag", test_config={})
class DirMagFlow(FlowParam):
    """Direction-magnitude flow: m = softplus(m~), v = v~ / sqrt(|v~|^2 + eps^2), dP = m v (paper eq. flow_param)."""

    num_channels = 4

    def __init__(self, eps: float = 1e-4) -> None:
        super().__init__()
        self.eps = eps

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random raw outputs (batch_size, 5, 4)."""
        return (torch.randn(batch_size, 5, 4),)

    def forward(self, raw: Tensor) -> dict[str, Tensor]:
        """raw (..., 4) -> flow (..., 3), flow_dir (..., 3) (|v| < 1), flow_mag (...) >= 0."""
        if raw.shape[-1] != 4:
            raise ValueError(f"dir_mag flow expects 4 raw channels, got {raw.shape[-1]}")
        v = raw[..., :3]
        # eps inside the square root keeps the direction's gradient finite at v~ = 0
        direction = v / torch.sqrt((v * v).sum(-1, keepdim=True) + self.eps**2)
        mag = F.softplus(raw[..., 3])
        return {"flow": mag[..., None] * direction, "flow_dir": direction, "flow_mag": mag}


@FLOW_PARAMS.register("cartesian", test_config={})
class CartesianFlow(FlowParam):
    """Cartesian ablation: dP = raw (3 channels); direction and magnitude derived for the losses."""

    num_channels = 3

    def __init__(self, eps: float = 1e-4) -> None:
        super().__init__()
        self.eps = eps

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random raw outputs (batch_size, 5, 3)."""
        return (torch.randn(batch_size, 5, 3),)

    def forward(self, raw: Tensor) -> dict[str, Tensor]:
        """raw (..., 3) -> flow (..., 3), flow_dir (..., 3), flow_mag (...)."""
        if raw.shape[-1] != 3:
            raise ValueError(f"cartesian flow expects 3 raw channels, got {raw.shape[-1]}")
        norm = torch.sqrt((raw * raw).sum(-1) + self.eps**2)
        return {"flow": raw, "flow_dir": raw / norm[..., None], "flow_mag": norm}


@HEADS.register("flow", test_config={"dim": 16, "param": {"name": "dir_mag"}})
class FlowHead(QueryHead):
    """Scene flow from q_c through a registered parameterization -> {flow, flow_dir, flow_mag, flow_raw}."""

    def __init__(self, dim: int, param: dict | str = "dir_mag", hidden: int = 64) -> None:
        super().__init__()
        self.dim = dim
        self.param = FLOW_PARAMS.build(param)
        channels = getattr(self.param, "num_channels", None)
        if not isinstance(channels, int) or channels < 1:
            raise ContractError(
                f"flow parameterization {type(self.param).__name__} must declare num_channels "
                f"(an int >= 1, the raw channels it reads; subclass uq4r.contracts.FlowParam), got {channels!r}"
            )
        self.mlp = mlp2(dim, hidden, self.param.num_channels)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random query features (batch_size, 5, dim)."""
        return (torch.randn(batch_size, 5, self.dim),)

    def provides(self) -> dict[str, Shape]:
        """The parameterization's keys over (B, Q) (flow, flow_dir, flow_mag, ...) and flow_raw (B, Q, C)."""
        spec = self.param.provides() if hasattr(self.param, "provides") else {}
        out = {k: ("B", "Q", *(s[1:] if s and s[0] == "..." else s)) for k, s in spec.items()}
        return {**out, "flow_raw": ("B", "Q", self.param.num_channels)}

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x (B, Q, dim) -> flow (B, Q, 3) in the view-0 frame, flow_dir, flow_mag (B, Q), flow_raw."""
        raw = self.mlp(x)
        return {**self.param(raw), "flow_raw": raw}


@HEADS.register("flow_depth_cue", test_config={"dim": 16, "param": {"name": "dir_mag"}})
class FlowFromDepthCue(FlowHead):
    """Scene flow from q_c plus the depth change seen along the match (``input: qc_depth_cue``; a small-scale aid).

    Motion along view t's optical axis shows in the images only as a change of depth; on the
    fast regime it holds half of the flow's energy and is what the recipe's flow misses most
    (docs/small_scale.md). The model passes ``cue`` (B, Q, 3) = [log D(uv, s), log D(u_m, t),
    their difference] from the dense depth map D at the source pixel and at the matcher's
    position u_m in view t; an MLP of it is added to q_c before the flow MLP. ``detach`` keeps
    the flow loss off the depth map and the match (they have their own terms).
    """

    def __init__(self, dim: int, param: dict | str = "dir_mag", hidden: int = 64, detach: bool = True) -> None:
        super().__init__(dim, param, hidden)
        self.detach = bool(detach)
        self.cue = nn.Sequential(nn.Linear(3, hidden), nn.GELU(), nn.Linear(hidden, dim))
        last = self.cue[-1]
        assert isinstance(last, nn.Linear)  # the Sequential ends in a Linear
        nn.init.normal_(last.weight, std=1e-3)  # starts as the plain flow head
        nn.init.zeros_(last.bias)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        """(q_c (batch_size, 5, dim), cue (batch_size, 5, 3))."""
        return torch.randn(batch_size, 5, self.dim), torch.randn(batch_size, 5, 3)

    def forward(self, x: Tensor, cue: Tensor) -> dict[str, Tensor]:  # type: ignore[override]
        """x (B, Q, dim), cue (B, Q, 3) -> flow (B, Q, 3) in the view-0 frame, flow_dir, flow_mag (B, Q), flow_raw."""
        if cue.shape != (*x.shape[:-1], 3):
            raise ValueError(f"{type(self).__name__}: cue must be {(*x.shape[:-1], 3)}, got {tuple(cue.shape)}")
        c = cue.detach() if self.detach else cue
        return super().forward(x + self.cue(c.to(x.dtype)))
