"""uq4r checkpoints: atomic writes, the resolved config inside, strict model loading, no code execution.

Format (a torch file): ``state_dict`` (model weights; keys either exactly
``model.state_dict()``'s or, in training checkpoints written by Lightning, prefixed
``model.``), ``config_yaml`` (the resolved config as YAML text) and ``uq4r_version``.
Training checkpoints also carry Lightning's optimizer/loop state for ``--resume``.

Every checkpoint is read with ``torch.load(weights_only=True)``: tensors and plain containers
only, plus the short allow-list ``SAFE_GLOBALS`` of harmless types Lightning may store. A file
whose pickle names anything else (``os.system`` ...) is refused before any of it runs.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from uq4r.errors import UserError
from uq4r.io.torch_files import SAFE_GLOBALS, atomic_torch_save, load_torch_file

__all__ = [
    "SAFE_GLOBALS",
    "load_torch_file",
    "atomic_torch_save",
    "save_model_checkpoint",
    "read_checkpoint",
    "model_state_dict",
    "load_model",
    "checkpoint_config",
]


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


def load_model(
    path: str | os.PathLike,
    map_location: str | torch.device = "cpu",
    *,
    config: Any = None,
    overrides: list[str] | tuple[str, ...] = (),
):
    """Rebuild the model from a checkpoint's config (or ``config``) and load its weights strictly -> UniQuery4R.

    The one model loader of the package (prediction, evaluation, sweeps and quickstart use it).
    ``overrides`` (dotlist) apply to that config; one that changes the architecture cannot apply to the
    weights and fails with a UserError naming it.
    """
    from uq4r.config import load_config
    from uq4r.factory import create_model
    from uq4r.io.state_dict import check_state_dict

    ckpt = read_checkpoint(path)
    from uq4r.io.weights import published_weights_skipped

    cfg = load_config(checkpoint_config(ckpt) if config is None else config, list(overrides))
    with published_weights_skipped():  # the checkpoint's weights replace any `weights:` file
        model = create_model(cfg)
    sd = model_state_dict(ckpt)
    if overrides:
        from uq4r.io.state_dict import mismatched_keys

        bad = mismatched_keys(model.state_dict(), sd)
        if bad:
            raise UserError(
                f"--override {' '.join(overrides)} does not fit the weights of checkpoint {path} "
                f"({len(bad)} tensors differ, e.g. {bad[0]}); drop it or evaluate a matching checkpoint"
            )
    src = f"checkpoint {path}" + (f" (loaded into config {config!r})" if config is not None else "")
    check_state_dict(model, sd, src)
    model.load_state_dict(sd, strict=True)
    return model.to(map_location)
