"""Published weights from a config key: ``model.backbone.weights: PATH`` / ``model.camera_head.weights: PATH``.

The file's key layout is detected from its prefixes, the part's keys are cut out of it and
loaded strictly (all or nothing) when the model is built::

    layout      backbone keys under            camera-head keys under
    da3         model.backbone.pretrained.     (none: DA3's cam_enc/cam_dec is another architecture)
    vggt        aggregator.                    camera_head.
    uq4r_ckpt   model.backbone.                model.camera_head.     (a ``uq4r train`` checkpoint)
    uq4r_model  backbone.                      camera_head.           (a UniQuery4R state dict)
    bare        (every key)                    (every key)            (the part's own state dict)

Files are ``.safetensors`` or torch files read with ``weights_only=True``. On the meta device
(``uq4r train --dry-run``) only the header is read and keys and shapes are checked. Also here:
``freeze_backbone`` for the fine-tuning variants (``train.freeze_backbone``,
``train.unfreeze_last_blocks``).
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from uq4r.backbones.pretrained import read_state_dict
from uq4r.io.state_dict import CheckpointError, check_state_dict

__all__ = [
    "LAYOUTS",
    "WeightsReport",
    "detect_layout",
    "pop_weights",
    "select_part",
    "load_part_weights",
    "apply_published_weights",
    "published_weights_skipped",
    "freeze_backbone",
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


def _block_lists(backbone: nn.Module) -> list[nn.ModuleList]:
    return [m for n, m in backbone.named_children() if isinstance(m, nn.ModuleList) and n.endswith("blocks")]


def freeze_backbone(backbone: nn.Module, unfreeze_last_blocks: int = 0) -> tuple[int, int]:
    """Freeze the backbone but its last ``unfreeze_last_blocks`` blocks (+ final norm) -> (frozen, trainable) counts.

    VGGT's frame and global block lists each keep their last N blocks. Parameters that were
    frozen already (VGGT's mask token) stay frozen.
    """
    n = int(unfreeze_last_blocks)
    if n < 0:
        raise ValueError(f"train.unfreeze_last_blocks must be >= 0, got {n}")
    was = {id(p): p.requires_grad for p in backbone.parameters()}
    for p in backbone.parameters():
        p.requires_grad_(False)
    if n:
        lists = _block_lists(backbone)
        if not lists:
            raise ValueError(f"train.unfreeze_last_blocks: {type(backbone).__name__} has no block list to unfreeze")
        depth = min(len(b) for b in lists)
        if n > depth:
            raise ValueError(f"train.unfreeze_last_blocks={n} but {type(backbone).__name__} has {depth} blocks")
        keep = [blk for b in lists for blk in b[len(b) - n :]]
        norm = getattr(backbone, "norm", None)
        keep += [norm] if isinstance(norm, nn.Module) else []
        for m in keep:
            for p in m.parameters():
                p.requires_grad_(was[id(p)])
    trainable = sum(p.numel() for p in backbone.parameters() if p.requires_grad)
    total = sum(p.numel() for p in backbone.parameters())
    return total - trainable, trainable
