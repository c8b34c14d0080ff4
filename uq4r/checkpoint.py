"""uq4r checkpoints: atomic writes, the resolved config inside, strict model loading.

Format (a torch file): ``state_dict`` (model weights; keys either exactly
``model.state_dict()``'s or, in training checkpoints written by Lightning, prefixed
``model.``), ``config_yaml`` (the resolved config as YAML text) and ``uq4r_version``.
Training checkpoints also carry Lightning's optimizer/loop state for ``--resume``.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import torch
from omegaconf import DictConfig, OmegaConf

__all__ = ["load_torch_file", "atomic_torch_save", "save_model_checkpoint", "read_checkpoint", "model_state_dict", "load_model", "checkpoint_config"]


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save to a temp file in the target folder, fsync, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_model_checkpoint(model: torch.nn.Module, path: str | os.PathLike, config: DictConfig | Mapping | None = None) -> Path:
    """Write an inference checkpoint {state_dict, config_yaml, uq4r_version} atomically."""
    from uq4r import __version__

    cfg = config if config is not None else getattr(model, "config", None)
    if cfg is None:
        raise ValueError("save_model_checkpoint needs a config (model.config is missing)")
    yaml = OmegaConf.to_yaml(cfg if isinstance(cfg, DictConfig) else OmegaConf.create(dict(cfg)), resolve=True)
    return atomic_torch_save({"state_dict": model.state_dict(), "config_yaml": yaml, "uq4r_version": __version__}, path)


def load_torch_file(path: str | os.PathLike, what: str = "checkpoint", weights_only: bool = True) -> Any:
    """torch.load onto the CPU; FileNotFoundError / ValueError naming ``what`` and the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return torch.load(str(path), map_location="cpu", weights_only=weights_only)
    except Exception as err:  # truncated / corrupt files surface as many exception types
        raise ValueError(f"could not read {what} {path}: truncated or corrupt ({type(err).__name__}: {err})") from err


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint file (CPU); clear errors for a missing, corrupt or foreign file."""
    # training checkpoints hold Lightning's loop state, which is not weights-only
    ckpt = load_torch_file(path, "checkpoint", weights_only=False)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise KeyError(f"checkpoint {path} has no 'state_dict' key (keys: {list(ckpt)[:10] if isinstance(ckpt, dict) else type(ckpt).__name__})")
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
        return {k[len("model."):]: v for k, v in sd.items() if k.startswith("model.")}
    return dict(sd)


def load_model(path: str | os.PathLike, map_location: str | torch.device = "cpu"):
    """Rebuild the model from a checkpoint's config and load its weights strictly -> UniQuery4R."""
    from uq4r.backbones.pretrained import check_state_dict
    from uq4r.config import create_model

    ckpt = read_checkpoint(path)
    model = create_model(checkpoint_config(ckpt))
    sd = model_state_dict(ckpt)
    check_state_dict(model, sd, f"checkpoint {path}")
    model.load_state_dict(sd, strict=True)
    return model.to(map_location)
