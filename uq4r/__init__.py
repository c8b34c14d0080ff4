"""uq4r: UniQuery4R -- feed-forward 4D reconstruction from a single query.

``uq4r.create_model("uq4r_tiny")`` builds a model from a shipped config; the registries
(``uq4r.BACKBONES`` ...) list every component a config can name.

``import uq4r`` registers every component (the component packages import torch). The model,
config and prediction entry points (``create_model``, ``UniQuery4R``, ``Predictor`` ...) load on
first use. The ``uq4r`` console script skips the registration until a sub-command runs, so
``uq4r --help`` answers without importing torch.
"""

from __future__ import annotations

import importlib as _importlib
import sys as _sys
from pathlib import Path as _Path
from typing import Any as _Any

from uq4r._version import __version__  # noqa: F401
from uq4r.registry import (  # noqa: F401  (stdlib only: cheap)
    ALL_REGISTRIES,
    BACKBONES,
    DATASETS,
    DECODERS,
    FLOW_PARAMS,
    HEADS,
    LOSSES,
    METRICS,
)

__all__ = [
    "create_model",
    "list_configs",
    "load_config",
    "register_components",
    "UniQuery4R",
    "EncodedClip",
    "QueryOutput",
    "Predictor",
    "BACKBONES",
    "DECODERS",
    "HEADS",
    "FLOW_PARAMS",
    "LOSSES",
    "DATASETS",
    "METRICS",
]

# public name -> module that defines it, imported on first access
_LAZY = {
    "create_model": "uq4r.factory",
    "list_configs": "uq4r.config",
    "load_config": "uq4r.config",
    "UniQuery4R": "uq4r.model",
    "EncodedClip": "uq4r.model",
    "QueryOutput": "uq4r.model",
    "Predictor": "uq4r.predict",
}
_COMPONENT_PACKAGES = ("backbones", "decoders", "heads", "losses", "data", "eval")


def register_components() -> None:
    """Import the component packages so that every registry is filled (idempotent)."""
    for name in _COMPONENT_PACKAGES:
        _importlib.import_module(f"uq4r.{name}")


def __getattr__(name: str) -> _Any:
    if name in _LAZY:
        value = getattr(_importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'uq4r' has no attribute '{name}'")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


def _is_console_script() -> bool:
    # the `uq4r` entry point: its sub-commands call register_components() themselves
    return bool(_sys.argv) and _Path(_sys.argv[0]).name in ("uq4r", "uq4r.exe", "uq4r-script.py")


if not _is_console_script():
    register_components()
