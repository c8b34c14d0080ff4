"""Weighted mixture over datasets (dataset ``mixture``) and the paper's mixture table.

Sample ``i`` of a mixture picks a member dataset with probability proportional to its weight
and a uniformly random index in it, both from an RNG seeded by ``seed + i`` (deterministic,
worker-safe). ``PAPER_MIXTURE`` is the supplementary's training mixture (relative weights);
members are given as registered dataset configs, e.g.
``{name: mixture, datasets: [{name: pointodyssey, root: ...}, {name: synthetic}], weights: [0.4, 1.0]}``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, cast

import torch
from torch.utils.data import Dataset

from uq4r.registry import DATASETS

__all__ = ["PAPER_MIXTURE", "MixtureDataset"]


class SizedDataset(Protocol):
    """A map-style dataset: the mixture draws member indices, so each member has a length."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Any: ...


PAPER_MIXTURE: dict[str, float] = {
    "pointodyssey": 0.4,
    "kubric4d": 1.0,
    "cotracker3_kubric": 1.0,
    "internal": 1.0,
    "hypersim": 0.1,
    "dl3dv": 0.1,
    "waymo": 1.0 / 15.0,
    "vkitti2": 1.0 / 15.0,
    "stereo4d": 1.0 / 15.0,
}


@DATASETS.register(
    "mixture",
    test_config={
        "datasets": [
            {"name": "synthetic", "num_clips": 2, "num_views": 3, "height": 28, "width": 28, "num_queries": 16},
            {
                "name": "synthetic",
                "num_clips": 2,
                "num_views": 2,
                "height": 28,
                "width": 28,
                "num_queries": 16,
                "seed": 100,
            },
        ],
        "weights": [1.0, 0.5],
        "num_samples": 4,
    },
)
class MixtureDataset(Dataset):
    """Draw samples from member datasets in proportion to ``weights`` (need not sum to one)."""

    def __init__(
        self,
        datasets: Sequence[Mapping[str, Any] | Dataset],
        weights: Sequence[float] | None = None,
        num_samples: int | None = None,
        seed: int = 0,
    ) -> None:
        if not datasets:
            raise ValueError("a mixture needs at least one dataset")
        members = [d if isinstance(d, Dataset) else DATASETS.build(d) for d in datasets]
        self.datasets = cast("list[SizedDataset]", members)  # torch's Dataset declares no __len__; map-style ones do
        w = torch.tensor([1.0] * len(self.datasets) if weights is None else [float(x) for x in weights])
        if w.numel() != len(self.datasets):
            raise ValueError(f"got {w.numel()} weights for {len(self.datasets)} datasets")
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"mixture weights must be >= 0 with a positive sum, got {w.tolist()}")
        empty = [i for i, d in enumerate(self.datasets) if len(d) == 0 and w[i] > 0]
        if empty:
            raise ValueError(f"mixture members {empty} are empty but have positive weight")
        self.probs = w / w.sum()
        self.num_samples = int(num_samples) if num_samples is not None else sum(len(d) for d in self.datasets)
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.num_samples

    def locate(self, index: int) -> tuple[int, int]:
        """(member dataset, index in it) of mixture sample ``index``."""
        g = torch.Generator().manual_seed(self.seed * 7_919 + int(index))
        k = int(torch.multinomial(self.probs, 1, generator=g))
        j = int(torch.randint(0, len(self.datasets[k]), (1,), generator=g))
        return k, j

    def __getitem__(self, index: int) -> dict[str, Any]:
        """The sample-contract dict of mixture sample ``index``."""
        if not 0 <= index < self.num_samples:
            raise IndexError(f"index {index} out of range for a mixture of {self.num_samples} samples")
        k, j = self.locate(index)
        return self.datasets[k][j]
