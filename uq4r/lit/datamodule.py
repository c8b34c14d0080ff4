"""LightningDataModule: a weighted dataset mixture indexed by training step (exactly resumable).

Sample ``i`` of training is a pure function of ``(seed, i)``: the dataset is drawn by the
mixture weights and the clip inside it from a generator seeded with ``seed + i``, and any
augmentation randomness runs under the same seed. After ``--resume`` the sampler starts
at ``global_step * batch_size``, so an interrupted run sees the very batches an
uninterrupted one would.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from omegaconf import DictConfig
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Sampler

from uq4r.config import to_dict
from uq4r.data.collate import collate_samples
from uq4r.data.mixture import MixtureDataset
from uq4r.registry import DATASETS

__all__ = ["StepMixture", "StartAtSampler", "UQ4RDataModule", "build_datasets", "collate"]


def build_datasets(nodes: Mapping[str, Any]) -> dict[str, Dataset]:
    """{key: dataset config node} -> {key: built dataset} (null nodes are skipped)."""
    out = {}
    for key, node in nodes.items():
        if node is None:
            continue
        out[key] = DATASETS.build(to_dict(node))
    if not out:
        raise ValueError("no training dataset configured (data.train.datasets is empty)")
    return out


class StepMixture(MixtureDataset):
    """The data package's weighted mixture, with any augmentation RNG pinned to the index.

    Item i depends only on ``(seed, i)``; ``length`` (mutable) is the number of items.
    """

    def __init__(
        self,
        datasets: Mapping[str, Dataset],
        weights: Mapping[str, float] | None,
        length: int,
        seed: int,
        depth_images: tuple[Dataset, int] | None = None,
    ) -> None:
        self.names = list(datasets)
        self.depth_images = depth_images
        unknown = sorted(set(weights or {}) - set(self.names))
        if unknown:
            raise KeyError(f"mixture weights name unknown datasets {unknown}; datasets: {self.names}")
        w = [float((weights or {}).get(n, 1.0)) for n in self.names]
        super().__init__([datasets[n] for n in self.names], w, num_samples=int(length), seed=int(seed))

    @property
    def length(self) -> int:
        """Number of items."""
        return self.num_samples

    @length.setter
    def length(self, value: int) -> None:
        self.num_samples = int(value)

    def __getitem__(self, index: int) -> dict[str, Any]:
        # augmentations inside the datasets draw from the global RNG: pin it to the index
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + int(index))
            sample = super().__getitem__(index)
            if self.depth_images is not None:
                sample["depth_images"] = self.extra_depth_images(int(index))
            return sample

    def extra_depth_images(self, index: int) -> dict[str, Tensor]:
        """Item ``index``'s extra single views of other scenes -> {images (N, 3, H, W), depth/depth_valid (N, H, W)}."""
        assert self.depth_images is not None
        source, n = self.depth_images
        length = len(source)  # type: ignore[arg-type]
        views = [source[(index * n + k) % length] for k in range(n)]
        return {
            "images": torch.stack([v["images"][0] for v in views]),
            "depth": torch.stack([v["depth"][0] for v in views]),
            "depth_valid": torch.stack([v["depth_valid"][0] for v in views]),
        }


class StartAtSampler(Sampler[int]):
    """This rank's share of ``start, start+1, ...``: indices start + rank, start + rank + world, ...

    ``start`` is an int or a callable read each time an iterator is made: Lightning may
    re-create the loader iterator after a resume (once a batch has already been drawn), and
    reading the live global step then keeps the sequence exact.
    """

    def __init__(self, length: int, start: int | Callable[[], int] = 0, rank: int = 0, world_size: int = 1) -> None:
        self.length, self.rank, self.world = int(length), int(rank), int(world_size)
        self._start = start

    @property
    def start(self) -> int:
        """First global index of the next iterator."""
        return int(self._start() if callable(self._start) else self._start)

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.start + self.rank, self.length, self.world))

    def __len__(self) -> int:
        return len(range(self.start + self.rank, self.length, self.world))


def depth_images_source(train: Any) -> tuple[Dataset, int] | None:
    """``data.train.depth_images: {num, dataset}`` -> (its dataset, N) or None when unset or num is 0.

    Each training item then carries N single views of other scenes (view 0 of N consecutive
    clips of ``dataset``) that the step encodes as one-view clips for the dense depth terms
    with ``queries: images``: at CPU scale one clip of correlated views per step is too little
    scene diversity for dense depth (docs/small_scale.md).
    """
    node = train.get("depth_images") if hasattr(train, "get") else None
    if not node or not int(node.get("num", 0) or 0):
        return None
    num = int(node["num"])
    if num < 0:
        raise ValueError(f"data.train.depth_images.num must be >= 0, got {num}")
    if not node.get("dataset"):
        raise ValueError("data.train.depth_images needs a dataset: {num: N, dataset: {name: synthetic, ...}}")
    return DATASETS.build(to_dict(node["dataset"])), num


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch samples with the data package's collate (pads views/queries of ragged clips); stacks extra depth images."""
    extra = [s.pop("depth_images") for s in samples if "depth_images" in s]
    batch = collate_samples(samples)
    if extra:
        if len(extra) != len(samples):
            raise ValueError("either every sample of a batch carries depth_images or none does")
        batch["depth_images"] = {k: torch.stack([e[k] for e in extra]) for k in extra[0]}
    return batch


class UQ4RDataModule(pl.LightningDataModule):
    """Builds the training mixture and the validation set from the ``data`` config section."""

    def __init__(self, config: DictConfig, seed: int = 0) -> None:
        super().__init__()
        self.cfg = config
        self.seed = int(seed)
        self.train_set: StepMixture | None = None
        self.val_set: Dataset | None = None

    def setup(self, stage: str | None = None) -> None:
        """Build datasets once (cheap for the procedural generator)."""
        d = self.cfg.data
        if self.train_set is None:
            datasets = build_datasets(d.train.datasets)
            steps = int(self.cfg.train.max_steps)
            weights = dict(d.train.get("weights") or {})
            unknown = sorted(set(weights) - set(d.train.datasets))
            if unknown:
                raise KeyError(
                    f"data.train.weights name unknown datasets {unknown}; datasets: {list(d.train.datasets)}"
                )
            weights = {k: v for k, v in weights.items() if k in datasets}  # members switched off with null
            self.train_set = StepMixture(
                datasets, weights, steps * int(d.batch_size), self.seed, depth_images_source(d.train)
            )
        if self.val_set is None and d.get("val"):
            self.val_set = DATASETS.build(to_dict(d.val))

    def train_dataloader(self) -> DataLoader:
        """Step-indexed loader starting where the (restored) trainer left off."""
        assert self.train_set is not None, "setup('fit') builds the training set"
        start: int | Callable[[], int] = 0
        rank, world = 0, 1
        if self.trainer is not None:
            trainer, bs = self.trainer, int(self.cfg.data.batch_size)
            rank, world = trainer.global_rank, trainer.world_size
            start = lambda: int(trainer.global_step) * bs * world  # noqa: E731
            # every rank needs max_steps batches of its own (items are pure functions of the index)
            self.train_set.length = int(self.cfg.train.max_steps) * bs * world
        sampler = StartAtSampler(len(self.train_set), start, rank, world)
        return DataLoader(
            self.train_set,
            batch_size=int(self.cfg.data.batch_size),
            sampler=sampler,
            num_workers=int(self.cfg.data.num_workers),
            collate_fn=collate,
            persistent_workers=False,
        )

    def val_dataloader(self) -> DataLoader | list:
        """Held-out clips (empty when no val set is configured)."""
        if self.val_set is None:
            return []
        return DataLoader(self.val_set, batch_size=1, num_workers=0, collate_fn=collate)
