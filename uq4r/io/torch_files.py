"""Reading and writing torch files safely: atomic saves, weights-only loads with a short allow-list.

Every torch file uq4r reads goes through ``load_torch_file`` (checkpoints, published weights,
parity fixtures, resumed training state); every one it writes through ``atomic_torch_save``.
"""

from __future__ import annotations

import importlib
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

import torch

from uq4r.errors import UserError

__all__ = ["SAFE_GLOBALS", "atomic_torch_save", "load_torch_file"]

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
    kw: dict[str, Any] = {"map_location": "cpu", "weights_only": True, "mmap": mmap}
    try:
        return torch.load(str(path), **kw)
    except pickle.UnpicklingError as err:
        needs = _unsafe_globals(path) or _globals_named_in(err)
        if needs and all(n in SAFE_GLOBALS for n in needs):
            try:
                with torch.serialization.safe_globals([_import_global(n) for n in needs]):
                    return torch.load(str(path), **kw)
            except Exception as err2:
                raise UserError(
                    f"could not read {what} {path}: truncated or corrupt ({type(err2).__name__}: {err2})"
                ) from err2
        if needs:
            shown = ", ".join(needs[:6]) + (" ..." if len(needs) > 6 else "")
            raise UserError(
                f"refusing to load {what} {path}: unpickling it would run code ({shown}); uq4r checkpoints hold only "
                "tensors and plain containers. If you trust the file, re-save its state_dict with plain torch.save"
            ) from None
        raise UserError(
            f"could not read {what} {path}: truncated, corrupt or not a weights-only torch file "
            f"({_unpickler_detail(err)})"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as err:  # truncated / corrupt files surface as many types
        raise UserError(
            f"could not read {what} {path}: truncated or corrupt ({type(err).__name__}: {_first_line(err)})"
        ) from err


def _unpickler_detail(err: BaseException) -> str:
    """The specific part of torch's long weights-only error ("Unsupported operand 149")."""
    text = str(err)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0]
    return " ".join(text.split())[:200] or type(err).__name__


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__
