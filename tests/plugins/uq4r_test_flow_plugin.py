"""A third-party flow parameterization living outside the package: one file, picked up through YAML ``imports:``."""

import torch
from torch import Tensor
from torch.nn import functional as F

from uq4r.contracts import FlowParam
from uq4r.registry import FLOW_PARAMS


@FLOW_PARAMS.register("test_plugin_spherical", test_config={})
class SphericalFlow(FlowParam):
    """Toy plugin: raw (theta, phi, m~) -> unit direction on the sphere, magnitude softplus(m~), flow = m v."""

    num_channels = 3

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random raw outputs (batch_size, 5, 3)."""
        return (torch.randn(batch_size, 5, 3),)

    def forward(self, raw: Tensor) -> dict[str, Tensor]:
        """raw (..., 3) -> flow (..., 3), flow_dir (..., 3) of norm 1, flow_mag (...) >= 0."""
        theta, phi, m = raw.unbind(-1)
        direction = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], dim=-1)
        mag = F.softplus(m)
        return {"flow": mag[..., None] * direction, "flow_dir": direction, "flow_mag": mag}
