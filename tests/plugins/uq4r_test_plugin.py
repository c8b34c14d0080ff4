"""A third-party head living outside the package: one file, picked up through YAML ``imports:``."""

import torch
from torch import Tensor, nn

from uq4r.contracts import QueryHead, Shape
from uq4r.registry import HEADS


@HEADS.register("test_plugin_motion_energy", test_config={"dim": 8})
class MotionEnergyHead(QueryHead):
    """Toy plugin head: x (B, Q, dim) -> {"motion_energy": (B, Q)} >= 0."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.lin = nn.Linear(dim, 1)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random query features (batch_size, 3, dim)."""
        return (torch.randn(batch_size, 3, self.dim),)

    def provides(self) -> dict[str, Shape]:
        """{"motion_energy": (B, Q)}."""
        return {"motion_energy": ("B", "Q")}

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x (B, Q, dim) -> {"motion_energy": (B, Q)}."""
        return {"motion_energy": nn.functional.softplus(self.lin(x)).squeeze(-1)}
