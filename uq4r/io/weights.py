"""Published weight files: reading them, their key layouts, strict loading into one part of a model.

A config names them with ``model.backbone.weights: PATH`` / ``model.camera_head.weights: PATH``.
The file's key layout is detected from its prefixes, the part's keys are cut out of it and
loaded strictly (all or nothing) after the model is built::

    layout      backbone keys under            camera-head keys under
    da3         model.backbone.pretrained.     (none: DA3's cam_enc/cam_dec is another architecture)
    vggt        aggregator.                    camera_head.
    uq4r_ckpt   model.backbone.                model.camera_head.     (a ``uq4r train`` checkpoint)
    uq4r_model  backbone.                      camera_head.           (a UniQuery4R state dict)
    bare        (every key)                    (every key)            (the part's own state dict)

Files are ``.safetensors`` or torch files read with ``weights_only=True`` (``read_state_dict``).
On the meta device (``uq4r train --dry-run``) only the header is read and keys and shapes are
checked. ``load_pretrained`` loads a file or state dict into one module strictly, through the
module's ``checkpoint_filter_fn`` (a backbone family's key map); ``uq4r.factory.create_model``
applies the ``weights:`` keys after building the model (``pop_weights``, ``apply_published_weights``).
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from uq4r.io.state_dict import CheckpointError, check_state_dict
from uq4r.io.torch_files import load_torch_file

StateDict = dict[str, Tensor]

__all__ = [
    "LAYOUTS",
    "WeightsReport",
    "detect_layout",
    "pop_weights",
    "select_part",
    "load_part_weights",
    "apply_published_weights",
    "published_weights_skipped",
    "read_state_dict",
    "strip_prefix",
    "load_pretrained",
]

# layout -> {part: key prefix in the file}; a part missing from a layout cannot be loaded from it
LAYOUTS: dict[str, dict[str, str]] = {
    "da3": {"backbone": "model.backbone.pretrained."},
    "vggt": {"backbone": "aggregator.", "camera_head": "camera_head."},
    "uq4r_ckpt": {"backbone": "model.backbone.", "camera_head": "model.camera_head."},
    "uq4r_model": {"backbone": "backbone.", "camera_head": "camera_head."},
    "bare": {"backbone": "", "camera_head": ""},
}
PARTS = ("backbone", "camera_head")
_SKIP = False  # set by published_weights_skipped()


@dataclass(frozen=True)
class WeightsReport:
    """What one ``weights:`` key loaded (or, on the meta device, checked)."""

    part: str
    path: str
    layout: str
    loaded: int
    skipped: int
    checked_only: bool

    def line(self) -> str:
        """One log line: file, layout and key counts."""
        verb = "checked (meta device, nothing loaded)" if self.checked_only else "loaded"
        return (
            f"model.{self.part}.weights: {Path(self.path).name} ({self.layout} layout): {self.loaded} keys {verb}, "
            f"{self.skipped} skipped by the prefix filter"
        )


def detect_layout(keys: list[str] | Mapping[str, Any]) -> str:
    """Name of the published key layout of a state dict's keys (see ``LAYOUTS``)."""
    keys = list(keys)

    def has(prefix: str) -> bool:
        return any(k.startswith(prefix) for k in keys)

    if has("model.backbone.pretrained.") or has("module.backbone.pretrained.") or has("model.da3"):
        return "da3"
    if has("aggregator."):
        return "vggt"
    if has("model.backbone.") or has("model.camera_head."):
        return "uq4r_ckpt"
    if has("backbone.") or (has("camera_head.") and has("pyramid.")):
        return "uq4r_model"
    if has("camera_head."):
        return "vggt"  # a VGGT file cut down to its camera head
    return "bare"


def pop_weights(*nodes: Mapping[str, Any] | str | None) -> tuple[Any, ...]:
    """Component config nodes without their ``weights`` key, then {part: path} for the parts that had one.

    Call with (backbone, camera_head) nodes; returns (backbone, camera_head, weights).
    """
    out: list[Any] = []
    weights: dict[str, str] = {}
    for part, node in zip(PARTS, nodes):
        if isinstance(node, Mapping) and "weights" in node:
            node = dict(node)
            path = node.pop("weights")
            if path is not None:
                if not isinstance(path, (str, os.PathLike)):
                    raise TypeError(f"model.{part}.weights must be a file path or null, got {path!r}")
                weights[part] = str(path)
        out.append(node)
    return (*out, weights)


def select_part(sd: Mapping[str, Tensor], part: str) -> tuple[dict[str, Tensor], str, int]:
    """The ``part``'s keys of a published state dict, prefix removed -> (state dict, detected layout, keys skipped)."""
    layout = detect_layout(sd)
    prefix = LAYOUTS[layout].get(part)
    if prefix is None:
        have = sorted(p for p, parts in LAYOUTS.items() if part in parts and p != "bare")
        raise CheckpointError(
            f"a {layout}-layout checkpoint holds no weights for model.{part} (layouts that do: {have})"
        )
    sel = {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}
    if not sel:
        raise CheckpointError(
            f"model.{part}.weights: no keys under '{prefix}' in this {layout}-layout file (first keys: {list(sd)[:5]})"
        )
    return sel, layout, len(sd) - len(sel)


def load_part_weights(module: nn.Module, part: str, path: str | os.PathLike, quiet: bool = False) -> WeightsReport:
    """Strictly load the ``part`` weights of a published checkpoint into ``module`` -> WeightsReport.

    On the meta device nothing is read but the keys and shapes, which are checked all the same.
    Raises CheckpointError naming the detected layout and the first missing / unexpected keys.
    """
    path = Path(path)
    meta = any(p.is_meta for p in module.parameters())
    sel, layout, skipped = select_part(read_state_dict(path, shapes_only=meta), part)
    filter_fn = getattr(module, "checkpoint_filter_fn", None)
    if filter_fn is not None and layout in ("da3", "vggt"):
        sel = filter_fn(sel)  # the family's legacy spellings (e.g. DA3's camera_token_extra)
    try:
        check_state_dict(module, sel, f"model.{part}.weights {path}")
    except CheckpointError as err:
        raise CheckpointError(
            f"{err} (detected {layout} layout: {len(sel)} keys taken from prefix "
            f"'{LAYOUTS[layout][part]}', {skipped} skipped)"
        ) from None
    if not meta:
        module.load_state_dict(sel, strict=True)
    report = WeightsReport(part, str(path), layout, len(sel), skipped, meta)
    if not quiet:
        print(f"uq4r: {report.line()}", file=sys.stderr, flush=True)
    return report


def apply_published_weights(model: nn.Module, weights: Mapping[str, str]) -> list[WeightsReport]:
    """Load every {part: path} of ``pop_weights`` into ``model.<part>`` -> the reports (UniQuery4R keeps them)."""
    reports: list[WeightsReport] = []
    if not _SKIP:
        for part, path in weights.items():
            module = getattr(model, part, None)
            if module is None:
                raise KeyError(f"model.{part}.weights is set but the model has no {part}")
            reports.append(load_part_weights(module, part, path))
    return reports


@contextlib.contextmanager
def published_weights_skipped() -> Iterator[None]:
    """Build models without reading ``weights:`` files (a uq4r checkpoint's weights replace them anyway)."""
    global _SKIP
    previous, _SKIP = _SKIP, True
    try:
        yield
    finally:
        _SKIP = previous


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
