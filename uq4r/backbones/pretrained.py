"""The table of published backbone checkpoints: one ``PretrainedCfg`` (metadata) per release.

Each backbone family registers its published checkpoints here (architecture arguments stay in
the constructors) and defines a ``checkpoint_filter_fn`` that maps the published key layout onto
its module's keys. Reading the files and loading them strictly is ``uq4r.io.weights``; nothing
downloads: a user passes the path of a checkpoint they obtained themselves.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["PretrainedCfg", "PRETRAINED", "register_pretrained"]


@dataclass(frozen=True)
class PretrainedCfg:
    """Metadata of one published checkpoint (kept apart from architecture arguments)."""

    name: str
    family: str
    architecture: str
    licence: str
    source: str
    input_size: tuple[int, int, int] = (3, 518, 518)
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    notes: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)


PRETRAINED: dict[str, PretrainedCfg] = {}


def register_pretrained(cfg: PretrainedCfg) -> PretrainedCfg:
    """Add a pretrained entry to the table (name must be unique)."""
    if cfg.name in PRETRAINED and PRETRAINED[cfg.name] != cfg:
        raise KeyError(f"pretrained entry '{cfg.name}' already registered")
    PRETRAINED[cfg.name] = cfg
    return cfg
