"""The uq4r checkpoint format: atomic writes, the resolved config inside, weights-only reads, no code execution.

Format (a torch file): ``state_dict`` (model weights; keys either exactly
``model.state_dict()``'s or, in training checkpoints written by Lightning, prefixed
``model.``), ``config_yaml`` (the resolved config as YAML text) and ``uq4r_version``.
Training checkpoints also carry Lightning's optimizer/loop state for ``--resume``.

Every checkpoint is read with ``torch.load(weights_only=True)``: tensors and plain containers
only, plus the short allow-list ``uq4r.io.torch_files.SAFE_GLOBALS`` of harmless types Lightning
may store. A file whose pickle names anything else (``os.system`` ...) is refused before any of it
runs. ``uq4r.factory.load_model`` rebuilds the model from such a file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from uq4r.io.torch_files import atomic_torch_save, load_torch_file

__all__ = ["save_model_checkpoint", "read_checkpoint", "model_state_dict", "checkpoint_config"]


def save_model_checkpoint(
    model: torch.nn.Module, path: str | os.PathLike, config: DictConfig | Mapping | None = None
) -> Path:
    """Write an inference checkpoint {state_dict, config_yaml, uq4r_version} atomically."""
    from uq4r._version import __version__

    cfg = config if config is not None else getattr(model, "config", None)
    if cfg is None:
        raise ValueError("save_model_checkpoint needs a config (model.config is missing)")
    yaml = OmegaConf.to_yaml(cfg if isinstance(cfg, DictConfig) else OmegaConf.create(dict(cfg)), resolve=True)
    return atomic_torch_save({"state_dict": model.state_dict(), "config_yaml": yaml, "uq4r_version": __version__}, path)


def read_checkpoint(path: str | os.PathLike, mmap: bool = False) -> dict[str, Any]:
    """Load a checkpoint file (CPU, weights only) -> dict; clear errors for a missing, corrupt, unsafe or foreign file."""
    ckpt = load_torch_file(path, "checkpoint", mmap=mmap)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise KeyError(
            f"checkpoint {path} has no 'state_dict' key (keys: {list(ckpt)[:10] if isinstance(ckpt, dict) else type(ckpt).__name__})"
        )
    if "config_yaml" not in ckpt:
        raise KeyError(f"checkpoint {path} has no 'config_yaml' key: it was not written by uq4r")
    return ckpt


def checkpoint_config(ckpt: Mapping[str, Any]) -> DictConfig:
    """The resolved config stored in a checkpoint."""
    return OmegaConf.create(ckpt["config_yaml"])


def model_state_dict(ckpt: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """Model weights from a checkpoint, with Lightning's ``model.`` prefix removed."""
    sd = ckpt["state_dict"]
    if any(k.startswith("model.") for k in sd):
        return {k[len("model.") :]: v for k, v in sd.items() if k.startswith("model.")}
    return dict(sd)
