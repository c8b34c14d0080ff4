"""Pretrained-weight metadata and strict, all-or-nothing checkpoint loading from local files.

Nothing here downloads: a user passes the path of a checkpoint they obtained themselves.
Each backbone family registers its published checkpoints as ``PretrainedCfg`` entries
(architecture arguments stay in the constructors) and a ``filter_fn`` that maps the
published key layout onto our module's keys.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from uq4r.io.state_dict import CheckpointError, check_state_dict

__all__ = [
    "PretrainedCfg",
    "PRETRAINED",
    "register_pretrained",
    "read_state_dict",
    "strip_prefix",
    "check_state_dict",
    "load_pretrained",
    "CheckpointError",
]

StateDict = dict[str, Tensor]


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


def read_state_dict(path: str | os.PathLike, shapes_only: bool = False) -> StateDict:
    """Read a ``.safetensors``, ``.pt`` or ``.pth`` file into a flat {key: tensor} dict.

    Torch files may nest the weights under ``state_dict`` / ``model`` / ``module``.
    ``shapes_only`` reads no tensor data (safetensors: meta tensors from the header; torch
    files: memory-mapped), enough to check a large checkpoint's keys and shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    suffix = path.suffix.lower()
    sd: object  # a torch file may hold anything; checked to be a {key: tensor} mapping below
    try:
        if suffix == ".safetensors":
            sd = _read_safetensors(path, shapes_only)
        elif suffix in (".pt", ".pth", ".bin", ".ckpt"):
            from uq4r.io.torch_files import load_torch_file

            sd = load_torch_file(path, "checkpoint file", mmap=shapes_only)
        else:
            raise ValueError(f"unsupported checkpoint format '{suffix}' for {path} (use .safetensors, .pt or .pth)")
    except (ValueError, FileNotFoundError):
        raise
    except Exception as err:  # truncated / corrupt files surface as many exception types
        raise ValueError(
            f"could not read checkpoint {path}: it is truncated or corrupt ({type(err).__name__}: {err})"
        ) from err
    for key in ("state_dict", "model", "module"):
        if isinstance(sd, Mapping) and key in sd and isinstance(sd[key], Mapping) and not isinstance(sd[key], Tensor):
            sd = sd[key]
            break
    if not isinstance(sd, Mapping):
        raise ValueError(f"checkpoint {path} does not hold a state dict (got {type(sd).__name__})")
    bad = [k for k, v in sd.items() if not isinstance(v, Tensor)]
    if bad:
        raise ValueError(f"checkpoint {path} holds non-tensor entries: {bad[:5]}")
    return dict(sd)


def _read_safetensors(path: Path, shapes_only: bool) -> StateDict:
    """All tensors of a safetensors file, or meta tensors of their shapes and dtypes (header only)."""
    from safetensors.torch import load_file

    if not shapes_only:
        return load_file(str(path))
    import torch
    from safetensors import safe_open

    out: StateDict = {}
    with safe_open(str(path), framework="pt") as f:
        for k in f.keys():
            sl = f.get_slice(k)
            dtype = getattr(
                torch,
                {
                    "BF16": "bfloat16",
                    "F16": "float16",
                    "F32": "float32",
                    "F64": "float64",
                    "I64": "int64",
                    "I32": "int32",
                    "I8": "int8",
                    "U8": "uint8",
                    "BOOL": "bool",
                }.get(sl.get_dtype(), "float32"),
            )
            out[k] = torch.empty(sl.get_shape(), dtype=dtype, device="meta")  # only shapes are checked
    return out


def strip_prefix(sd: Mapping[str, Tensor], prefix: str, keep_others: bool = False) -> StateDict:
    """Keys starting with ``prefix`` with it removed (others dropped unless ``keep_others``)."""
    out: StateDict = {}
    for k, v in sd.items():
        if k.startswith(prefix):
            out[k[len(prefix) :]] = v
        elif keep_others:
            out[k] = v
    return out


def load_pretrained(
    module: nn.Module,
    path: str | os.PathLike | Mapping[str, Tensor],
    filter_fn: Callable[[StateDict], StateDict] | None = None,
) -> nn.Module:
    """Strictly load a local checkpoint (path or state dict) into ``module``; all or nothing.

    ``filter_fn`` maps the published key layout to ours (default: the module's own
    ``checkpoint_filter_fn`` if it defines one). Missing, unexpected or wrong-shape keys
    raise CheckpointError before any parameter is touched.
    """
    source = str(path) if not isinstance(path, Mapping) else "state dict"
    sd = read_state_dict(path) if not isinstance(path, Mapping) else dict(path)
    if filter_fn is None:
        filter_fn = getattr(module, "checkpoint_filter_fn", None)
    if filter_fn is not None:
        sd = filter_fn(sd)
    check_state_dict(module, sd, source)
    module.load_state_dict(sd, strict=True)
    return module
