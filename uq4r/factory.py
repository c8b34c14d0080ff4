"""``create_model``: build UniQuery4R from a config (the layer above ``uq4r.config`` and ``uq4r.model``).

Its own module so that ``uq4r.config``, which every layer builds on, does not import the model.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from omegaconf import DictConfig, OmegaConf

from uq4r.config import apply_overrides, load_config

if TYPE_CHECKING:
    from uq4r.model import UniQuery4R

__all__ = ["create_model"]


def create_model(
    name_or_path_or_cfg: str | os.PathLike | Mapping[str, Any] | DictConfig = "uq4r_tiny", **overrides: Any
) -> UniQuery4R:
    """timm-style entry point: build UniQuery4R from a shipped name, YAML path or config.

    ``overrides`` address the ``model`` section: ``create_model("uq4r_tiny", dim=32)`` or
    ``create_model("uq4r_tiny", **{"decoder.num_blocks": 1})``. The resolved config is kept
    as ``model.config`` (and saved with every checkpoint).
    """
    from uq4r.model import UniQuery4R  # torch-heavy: loaded when a model is built

    cfg = load_config(name_or_path_or_cfg)
    if "model" not in cfg:
        # a bare model node was passed
        cfg = OmegaConf.create({"model": cfg})
    cfg = apply_overrides(cfg, {f"model.{k}": v for k, v in overrides.items()})
    model = UniQuery4R.from_config(cfg.model)
    model.config = cfg
    return model
