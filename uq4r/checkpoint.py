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

import importlib
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Mapping

import torch
from omegaconf import DictConfig, OmegaConf

from uq4r.errors import UserError

__all__ = ["SAFE_GLOBALS", "load_torch_file", "atomic_torch_save", "save_model_checkpoint", "read_checkpoint",
           "model_state_dict", "load_model", "checkpoint_config"]

# "module.Name" of the harmless classes a Lightning checkpoint may hold besides plain containers
SAFE_GLOBALS = ("lightning.fabric.utilities.data.AttributeDict",)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save to a temp file in the target folder, fsync, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the PID in the temp name lets the next run remove what a killed process left behind
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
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
    from uq4r._version import __version__

    cfg = config if config is not None else getattr(model, "config", None)
    if cfg is None:
        raise ValueError("save_model_checkpoint needs a config (model.config is missing)")
    yaml = OmegaConf.to_yaml(cfg if isinstance(cfg, DictConfig) else OmegaConf.create(dict(cfg)), resolve=True)
    return atomic_torch_save({"state_dict": model.state_dict(), "config_yaml": yaml, "uq4r_version": __version__}, path)


def _unsafe_globals(path: Path) -> list[str] | None:
    """Globals the file's pickle would import (read without running it); None if unreadable."""
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(str(path)))
    except Exception:  # not a torch zip file (a legacy or hand-made pickle): cannot be inspected
        return None


def _globals_named_in(err: BaseException) -> list[str] | None:
    """The global that torch's weights-only unpickler refused, from its message (legacy pickles)."""
    import re

    found = re.findall(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL) ([\w.]+)", str(err))
    return found or None


def _import_global(name: str) -> Any:
    mod, _, attr = name.rpartition(".")
    return getattr(importlib.import_module(mod), attr)


def load_torch_file(path: str | os.PathLike, what: str = "checkpoint", mmap: bool = False) -> Any:
    """torch.load(weights_only=True) onto the CPU -> object; FileNotFoundError / UserError naming ``what`` and the file.

    A file that needs arbitrary unpickling raises UserError and runs nothing; ``mmap`` maps
    tensors lazily (a cheap look at a large checkpoint's config and shapes).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    kw = {"map_location": "cpu", "weights_only": True, "mmap": mmap}
    try:
        return torch.load(str(path), **kw)
    except pickle.UnpicklingError as err:
        needs = _unsafe_globals(path) or _globals_named_in(err)
        if needs and all(n in SAFE_GLOBALS for n in needs):
            try:
                with torch.serialization.safe_globals([_import_global(n) for n in needs]):
                    return torch.load(str(path), **kw)
            except Exception as err2:
                raise UserError(f"could not read {what} {path}: truncated or corrupt ({type(err2).__name__}: {err2})") from err2
        if needs:
            shown = ", ".join(needs[:6]) + (" ..." if len(needs) > 6 else "")
            raise UserError(
                f"refusing to load {what} {path}: unpickling it would run code ({shown}); uq4r checkpoints hold only "
                "tensors and plain containers. If you trust the file, re-save its state_dict with plain torch.save"
            ) from None
        raise UserError(f"could not read {what} {path}: truncated, corrupt or not a weights-only torch file "
                        f"({_unpickler_detail(err)})") from None
    except (RuntimeError, EOFError, OSError, ValueError) as err:  # truncated / corrupt files surface as many types
        raise UserError(f"could not read {what} {path}: truncated or corrupt ({type(err).__name__}: {_first_line(err)})") from err


def _unpickler_detail(err: BaseException) -> str:
    """The specific part of torch's long weights-only error ("Unsupported operand 149")."""
    text = str(err)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0]
    return " ".join(text.split())[:200] or type(err).__name__


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def read_checkpoint(path: str | os.PathLike, mmap: bool = False) -> dict[str, Any]:
    """Load a checkpoint file (CPU, weights only) -> dict; clear errors for a missing, corrupt, unsafe or foreign file."""
    ckpt = load_torch_file(path, "checkpoint", mmap=mmap)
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
    from uq4r.state_dict import check_state_dict

    ckpt = read_checkpoint(path)
    from uq4r.weights import published_weights_skipped

    cfg = load_config(checkpoint_config(ckpt) if config is None else config, list(overrides))
    with published_weights_skipped():  # the checkpoint's weights replace any `weights:` file
        model = create_model(cfg)
    sd = model_state_dict(ckpt)
    if overrides:
        own = model.state_dict()
        bad = [k for k in own if k not in sd or tuple(sd[k].shape) != tuple(own[k].shape)] + [k for k in sd if k not in own]
        if bad:
            raise UserError(f"--override {' '.join(overrides)} does not fit the weights of checkpoint {path} "
                            f"({len(bad)} tensors differ, e.g. {bad[0]}); drop it or evaluate a matching checkpoint")
    src = f"checkpoint {path}" + (f" (loaded into config {config!r})" if config is not None else "")
    check_state_dict(model, sd, src)
    model.load_state_dict(sd, strict=True)
    return model.to(map_location)
