"""Inference precision: pick fp32 or bf16 for a device and run a model in it with the sensitive parts kept fp32.

``resolve_precision("auto", device)`` is bf16 where the hardware has fast bf16 matmuls (a CPU
reporting AMX or AVX-512 BF16, a CUDA GPU with bf16 support) and fp32 elsewhere: without those
instructions bf16 on a CPU is emulated and slower than fp32.

``inference_precision(dtype, device, model)`` applies bf16 by autocast: matmuls, linears,
convolutions and attention run in bf16 while weights stay fp32 (autocast caches each weight's bf16
copy within the region), so a checkpoint never needs converting. Measured on this Xeon
(docs/precision.md) autocast is within ~10 % of casting the whole model once and keeps layer
norms, residual sums and coordinates in fp32.

Kept fp32 inside the region (``sensitive_modules``): the camera head (quaternion / field-of-view
encodings feed geometry), every query head (confidences are ``1 + exp(logit)``; points, flow,
depth are geometry), the dense heads, the position embedding and backbones too narrow to gain;
the pyramid, fusion and decoder compute in bf16 and hand float32 on. Alignment and metrics run
outside the region; code that must call them inside one wraps them in ``fp32_region(device)``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

__all__ = [
    "PRECISIONS",
    "cpu_has_fast_bf16",
    "resolve_precision",
    "PrecisionModel",
    "precision_name",
    "inference_precision",
    "fp32_region",
    "fp32_modules",
    "sensitive_modules",
    "add_precision_argument",
]

PRECISIONS = ("auto", "fp32", "bf16")
_NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16"}
# /proc/cpuinfo flags of the instructions that make bf16 matmuls faster than fp32 ones
_FAST_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
# Backbones narrower than this encode in fp32 inside a bf16 region: at width 64 (tiny_vit,
# hybrid_vit) bf16 encoding was 0.70x of fp32 (casts and skinny GEMMs), at 384 (DA3-Small)
# 2.7x faster (benchmarks/results/runtime_precision_cpu.*, backbones_precision_cpu.*).
BF16_MIN_BACKBONE_WIDTH = 256


@functools.lru_cache(maxsize=4)
def cpu_has_fast_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True when the CPU reports AMX-BF16 or AVX-512 BF16 (Linux /proc/cpuinfo flags; False where unreadable)."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        # no /proc (macOS, Windows): torch's dispatch level names AVX-512 but not its BF16 subset, so
        # only a capability string that spells out AMX counts; 'auto' stays fp32 otherwise
        return "AMX" in torch.backends.cpu.get_cpu_capability().upper()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return any(f in flags for f in _FAST_BF16_FLAGS)
    return False


def resolve_precision(choice: str, device: str | torch.device) -> torch.dtype:
    """'auto' | 'fp32' | 'bf16' on ``device`` -> torch.float32 or torch.bfloat16 (ValueError for any other name)."""
    name = str(choice).lower()
    if name not in PRECISIONS:
        raise ValueError(f"unknown precision '{choice}'; choose one of {', '.join(PRECISIONS)}")
    if name == "fp32":
        return torch.float32
    dev = torch.device(device)
    if name == "bf16":
        if dev.type not in ("cpu", "cuda"):
            raise ValueError(f"precision bf16 is supported on cpu and cuda devices, not '{dev.type}'")
        return torch.bfloat16
    if dev.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else torch.float32
    if dev.type == "cpu":
        return torch.bfloat16 if cpu_has_fast_bf16() else torch.float32
    return torch.float32


def precision_name(dtype: torch.dtype) -> str:
    """torch.float32 / torch.bfloat16 -> 'fp32' / 'bf16' (ValueError for other dtypes)."""
    if dtype not in _NAMES:
        raise ValueError(f"no precision name for dtype {dtype}; supported: {list(_NAMES.values())}")
    return _NAMES[dtype]


def _cast(x: Any, dtype: torch.dtype) -> Any:
    """Floating tensors (also inside lists / tuples / dicts) -> ``dtype``; everything else unchanged."""
    if isinstance(x, Tensor):
        return x.to(dtype) if x.is_floating_point() and x.dtype != dtype else x
    if isinstance(x, (list, tuple)):
        return type(x)(_cast(v, dtype) for v in x)
    if isinstance(x, dict):
        return {k: _cast(v, dtype) for k, v in x.items()}
    return x


def fp32_region(device: str | torch.device) -> contextlib.AbstractContextManager:
    """A region where autocast is off on ``device``'s type: ops run in their inputs' dtype (float32 for fp32 inputs)."""
    return torch.autocast(torch.device(device).type, enabled=False)


def sensitive_modules(model: nn.Module) -> dict[str, list[nn.Module]]:
    """A UniQuery4R's submodules by how they run under bf16 -> {"fp32": [...], "fp32_out": [...]}.

    "fp32" (autocast off, float32 inputs): camera head, query heads, dense heads, position
    embedding, and a backbone narrower than ``BF16_MIN_BACKBONE_WIDTH`` (no faster in bf16). "fp32_out" (bf16 inside, float32 results): the pyramid, the source fusion, the
    decoder and the refiner, so that the model's ``uv.to(q_s.dtype)`` /
    ``token_centres(..., targets.dtype)`` stay float32 (bf16 coordinates are off by up to 1/256,
    which the 2^7 pi Fourier frequency turns into ~1.6 rad), sampling reads float32 maps, and
    each stage sees one dtype inside (the decoder's tiles write into a buffer of its input's dtype).
    """
    full: list[nn.Module] = []
    backbone = getattr(model, "backbone", None)
    width = getattr(backbone, "embed_dim", None)
    if isinstance(backbone, nn.Module) and isinstance(width, int) and width < BF16_MIN_BACKBONE_WIDTH:
        full.append(backbone)
    camera = getattr(model, "camera_head", None)
    if isinstance(camera, nn.Module):
        full.append(camera)
    for name in ("heads", "dense_heads"):
        group = getattr(model, name, None)
        if isinstance(group, nn.ModuleDict):
            full.extend(group.values())
    position = getattr(model, "position", None)
    if isinstance(position, nn.Module):
        full.append(position)
    out = [
        getattr(model, n)
        for n in ("pyramid", "fusion", "decoder", "refiner")
        if isinstance(getattr(model, n, None), nn.Module)
    ]
    return {"fp32": full, "fp32_out": out}


@contextlib.contextmanager
def fp32_modules(modules: list[nn.Module], device: str | torch.device, inside: bool = False) -> Iterator[None]:
    """While open, each module's forward returns float32 tensors; restored on exit.

    ``inside=False``: the forward itself runs with autocast off on float32 inputs.
    ``inside=True``: the forward runs in bf16 (floating inputs cast to it, so that ops autocast
    leaves alone, such as ``lerp``, see one dtype) and only its results are cast.
    """
    dev_type = torch.device(device).type
    patched: list[tuple[nn.Module, Any]] = []
    try:
        for m in modules:
            own = m.__dict__.get("forward")  # an instance-level forward (already patched) is kept and restored
            inner = m.forward

            def forward(*args: Any, __inner=inner, **kwargs: Any) -> Any:
                if inside:
                    return _cast(__inner(*_cast(args, torch.bfloat16), **_cast(kwargs, torch.bfloat16)), torch.float32)
                with torch.autocast(dev_type, enabled=False):
                    return _cast(__inner(*_cast(args, torch.float32), **_cast(kwargs, torch.float32)), torch.float32)

            m.forward = forward
            patched.append((m, own))
        yield
    finally:
        for m, own in reversed(patched):
            if own is None:
                del m.forward
            else:
                m.forward = own


@contextlib.contextmanager
def inference_precision(
    dtype: torch.dtype, device: str | torch.device, model: nn.Module | None = None
) -> Iterator[None]:
    """Run the enclosed model calls in ``dtype`` on ``device``: bf16 by autocast, fp32 as is.

    With ``model`` given, its ``sensitive_modules`` keep float32 inside the region (see there).
    Without it only autocast applies (any model; nothing kept fp32 beyond autocast's own list).
    """
    if dtype == torch.float32:
        yield
        return
    if dtype != torch.bfloat16:
        raise ValueError(f"inference_precision supports float32 and bfloat16, got {dtype}")
    dev_type = torch.device(device).type
    if dev_type not in ("cpu", "cuda"):
        raise ValueError(f"bf16 autocast is supported on cpu and cuda devices, not '{dev_type}'")
    keep = sensitive_modules(model) if model is not None else {"fp32": [], "fp32_out": []}
    with (
        fp32_modules(keep["fp32"], device),
        fp32_modules(keep["fp32_out"], device, inside=True),
        torch.autocast(dev_type, dtype=torch.bfloat16),
    ):
        yield


def add_precision_argument(parser: argparse.ArgumentParser, default: str = "auto") -> argparse.ArgumentParser:
    """Add ``--precision {auto,fp32,bf16}`` to a CLI parser -> the parser."""
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default,
        help="inference precision: auto = bf16 where the CPU has AMX / AVX-512 BF16 or the GPU supports bf16, "
        f"else fp32; sensitive parts (cameras, confidences, geometry) stay fp32 (default {default})",
    )
    return parser


class PrecisionModel(nn.Module):
    """A model whose ``encode`` / ``query`` / ``query_dense`` run in ``dtype`` (the policy of ``inference_precision``).

    For callers that only see a model (``uq4r eval``'s ``evaluate``): what they compute from the
    outputs -- alignment, metrics -- stays outside the bf16 region, because only the three model
    calls enter it. Every output is float32 (see ``sensitive_modules``).
    """

    def __init__(self, model: nn.Module, dtype: torch.dtype, device: str | torch.device) -> None:
        super().__init__()
        self.model = model
        self.dtype = dtype
        self.device_type = torch.device(device).type

    @property
    def backbone(self) -> nn.Module:
        """The wrapped model's backbone (callers read its ``patch_size``)."""
        return self.model.backbone  # type: ignore[return-value]  # UniQuery4R's attribute, typed nn.Module|Tensor

    def encode(self, images: torch.Tensor) -> Any:
        """images (B, T, 3, H, W) -> EncodedClip, computed in ``dtype``."""
        with inference_precision(self.dtype, self.device_type, self.model):
            return self.model.encode(images)  # type: ignore[operator]  # duck-typed UniQuery4R

    def query(self, *args: Any, **kwargs: Any) -> Any:
        """UniQuery4R.query in ``dtype`` -> QueryOutput (float32 tensors)."""
        with inference_precision(self.dtype, self.device_type, self.model):
            return self.model.query(*args, **kwargs)  # type: ignore[operator]  # duck-typed UniQuery4R

    def query_dense(self, *args: Any, **kwargs: Any) -> Any:
        """UniQuery4R.query_dense in ``dtype`` -> QueryOutput of (B, Hs, Ws, ...) float32 tensors."""
        with inference_precision(self.dtype, self.device_type, self.model):
            return self.model.query_dense(*args, **kwargs)  # type: ignore[operator]  # duck-typed UniQuery4R
