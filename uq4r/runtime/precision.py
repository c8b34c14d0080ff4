"""Inference precision: pick fp32 or bf16 for a device and run a model in it with the sensitive parts kept fp32.

``resolve_precision("auto", device)`` is bf16 where the hardware has fast bf16 matmuls (a CPU
reporting AMX or AVX-512 BF16, a CUDA GPU with bf16 support) and fp32 elsewhere: without those
instructions bf16 on a CPU is emulated and slower than fp32.

``inference_precision(dtype, device, model)`` applies bf16 two ways, per precision group the
model declares (``model.precision_groups()``, read by ``sensitive_modules``): the backbone (when
wide enough to gain) and parts in no group (the matcher) run under autocast (matmuls,
convolutions and attention in bf16, weights fp32, layer norms fp32); the pyramid, fusion,
decoder and refiner -- the per-query work -- have their weights cast to bf16 once per region
(``bf16_weights``) and run with autocast off, so no op casts activations and the decoder's GEMM
epilogues fuse (``uq4r.layers.fused``; the speed-ups are in docs/precision.md). The pyramid is
kept in bf16 (sampled in bf16, fused in bf16, q_s handed to the decoder in bf16); the decoder
hands float32 on. A checkpoint never needs converting: the float32 weights are restored on exit.

Kept fp32 inside the region: the camera head (quaternion / field-of-view encodings feed
geometry), the query heads' output layers (confidences are ``1 + exp(logit)``; points, flow,
depth are geometry; their hidden layers run in bf16, ``head_trunks``), the dense heads, the
position embedding and backbones too narrow to gain; the decoder and refiner hand them float32.
Alignment and metrics run outside the region; code that must call them inside one wraps them
in ``fp32_region(device)``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from uq4r.layers.fused import run_layers

__all__ = [
    "PRECISIONS",
    "cpu_has_fast_bf16",
    "resolve_precision",
    "PrecisionModel",
    "precision_name",
    "inference_precision",
    "fp32_region",
    "fp32_modules",
    "bf16_weights",
    "bf16_trunks",
    "head_trunks",
    "sensitive_modules",
    "declared_groups",
    "PRECISION_GROUPS",
    "add_precision_argument",
]

PRECISIONS = ("auto", "fp32", "bf16")
_NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16"}
# /proc/cpuinfo flags of the instructions that make bf16 matmuls faster than fp32 ones
_FAST_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
# Backbones narrower than this (their ``embed_dim``) encode in fp32 inside a bf16 region: narrow
# GEMMs lose more to the casts than bf16 gains (docs/precision.md has the figures per width).
BF16_MIN_BACKBONE_WIDTH = 256
# the groups a model's ``precision_groups()`` may declare (UniQuery4R.precision_groups says which part is where)
PRECISION_GROUPS = ("backbone", "fp32", "query_heads", "bf16_out", "fp32_out")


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


def declared_groups(model: nn.Module) -> dict[str, list[nn.Module]]:
    """``model.precision_groups()`` checked: every group of PRECISION_GROUPS present (maybe empty), modules only.

    TypeError when the model declares none: a bf16 region does not guess which parts are sensitive.
    """
    declare = getattr(model, "precision_groups", None)
    if not callable(declare):
        raise TypeError(f"{type(model).__name__} declares no precision_groups(); pass model=None for plain autocast")
    groups = dict(declare())
    unknown = sorted(set(groups) - set(PRECISION_GROUPS))
    if unknown:
        raise ValueError(
            f"{type(model).__name__}.precision_groups() names unknown group(s) {unknown}; known: {list(PRECISION_GROUPS)}"
        )
    out = {g: list(groups.get(g, ())) for g in PRECISION_GROUPS}
    for g, modules in out.items():
        bad = [type(m).__name__ for m in modules if not isinstance(m, nn.Module)]
        if bad:
            raise TypeError(f"{type(model).__name__}.precision_groups()['{g}'] holds non-modules {bad}")
    return out


def _narrow(backbone: nn.Module) -> bool:
    """Whether a backbone is too narrow to gain from bf16 (``embed_dim`` < BF16_MIN_BACKBONE_WIDTH)."""
    width = getattr(backbone, "embed_dim", 0)  # the Backbone contract's declared width (0: undeclared)
    return isinstance(width, int) and 0 < width < BF16_MIN_BACKBONE_WIDTH


def sensitive_modules(model: nn.Module) -> dict[str, list[nn.Module]]:
    """A model's declared precision groups -> how they run under bf16: {"fp32": [...], "bf16_out": [...], "fp32_out": [...]}.

    "fp32" (autocast off, float32 inputs): the declared "fp32" group (camera head, dense heads,
    position embedding, whose angles are float32 whatever the input, see ``FourierPosition``),
    the "query_heads" (whose hidden layers ``head_trunks`` runs in bf16) and a "backbone"
    narrower than ``BF16_MIN_BACKBONE_WIDTH`` (no faster in bf16). The rest run with their
    weights cast to bf16 and every op in bf16: "bf16_out" (the pyramid and the source fusion)
    hand bf16 on, so the pyramid is sampled in bf16 and q_s reaches the decoder without a cast
    either way; "fp32_out" (the decoder and the refiner) return float32, which the heads and the
    matcher take (each stage sees one dtype inside: the decoder's tiles write into a buffer of
    its input's dtype).
    """
    groups = declared_groups(model)
    narrow = [b for b in groups["backbone"] if _narrow(b)]
    return {
        "fp32": narrow + groups["fp32"] + groups["query_heads"],
        "bf16_out": groups["bf16_out"],
        "fp32_out": groups["fp32_out"],
    }


def head_trunks(model: nn.Module) -> list[nn.Sequential]:
    """The declared query heads' MLPs (an ``nn.Sequential`` from a Linear to a Linear, ``heads.mlp.mlp2``) -> list.

    In a bf16 region their hidden layers run in bf16 and their output layer in float32
    (``bf16_trunks``): the raw outputs (logits of confidences, points, flow, depth) stay float32
    computations, from hidden features that carry one bf16 rounding as the decoder's do.
    """
    return [
        m
        for head in declared_groups(model)["query_heads"]
        for m in head.modules()
        if isinstance(m, nn.Sequential) and len(m) >= 3 and isinstance(m[0], nn.Linear) and isinstance(m[-1], nn.Linear)
    ]


@contextlib.contextmanager
def _forwards(modules: list[nn.Module], wrap: Callable[[nn.Module], Callable[..., Any]]) -> Iterator[None]:
    """While open, each module's forward is ``wrap(module)``; restored on exit (an instance-level forward too)."""
    patched: list[tuple[nn.Module, Any]] = []
    try:
        for m in modules:
            own = m.__dict__.get("forward")  # an instance-level forward (already patched) is kept and restored
            m.forward = wrap(m)
            patched.append((m, own))
        yield
    finally:
        for m, own in reversed(patched):
            if own is None:
                del m.forward
            else:
                m.forward = own


def _trunk_forward(mlp: nn.Module, memo: dict[str, Tensor]) -> Callable[[Tensor], Tensor]:
    """An MLP's forward with every layer but the last in bf16 and the last in its input's dtype.

    ``memo`` holds the last input and its bf16 copy, shared by every trunk of a region: the heads
    of one query tile all read the same q_c, which is then cast once instead of once per head.
    """
    layers = list(mlp.children())

    def forward(x: Tensor) -> Tensor:
        if memo.get("x") is x:  # the memo keeps x alive, so the same object means the same data
            h = memo["h"]
        else:
            h = x.to(torch.bfloat16)
            memo.update(x=x, h=h)
        return layers[-1](run_layers(layers[:-1], h).to(x.dtype))

    return forward


@contextlib.contextmanager
def bf16_trunks(mlps: list[nn.Sequential]) -> Iterator[None]:
    """While open, each MLP runs its layers but the last in bf16 (weights cast once), the last in its input's dtype."""
    memo: dict[str, Tensor] = {}
    try:
        with (
            _forwards(list(mlps), lambda m: _trunk_forward(m, memo)),
            bf16_weights([layer for seq in mlps for layer in list(seq)[:-1]]),
        ):
            yield
    finally:
        memo.clear()  # the last tile's features are not kept past the region


@contextlib.contextmanager
def fp32_modules(
    modules: list[nn.Module], device: str | torch.device, inside: bool = False, out: torch.dtype = torch.float32
) -> Iterator[None]:
    """While open, each module's forward returns ``out`` (float32) tensors; restored on exit.

    ``inside=False``: the forward itself runs with autocast off on float32 inputs.
    ``inside=True``: the forward runs in bf16 with autocast off (floating inputs cast to bf16;
    the module's weights must be bf16 too, see ``bf16_weights``) and only its results are cast
    to ``out`` (``out=torch.bfloat16``: they stay bf16).
    """
    dev_type = torch.device(device).type
    dtype = torch.bfloat16 if inside else torch.float32

    def wrap(m: nn.Module) -> Callable[..., Any]:
        inner = m.forward

        def forward(*args: Any, **kwargs: Any) -> Any:
            with torch.autocast(dev_type, enabled=False):
                return _cast(inner(*_cast(args, dtype), **_cast(kwargs, dtype)), out)

        return forward

    with _forwards(modules, wrap):
        yield


@contextlib.contextmanager
def bf16_weights(modules: list[nn.Module]) -> Iterator[None]:
    """While open, the modules' floating parameters and buffers hold bf16 copies; the float32 data is restored on exit.

    Inference only (the copies are not what an optimizer steps). Casting once per region instead of
    autocast's per-op casts lets every op of the module run in one dtype: no activation casts around
    layer norms, and GEMM epilogues fuse (``uq4r.layers.fused``).
    """
    saved: list[tuple[Tensor, Tensor]] = []
    seen: set[int] = set()
    try:
        for m in modules:
            for p in [*m.parameters(), *m.buffers()]:
                if id(p) in seen or not p.is_floating_point() or p.dtype == torch.bfloat16:
                    continue
                seen.add(id(p))
                saved.append((p, p.data))
                p.data = p.data.to(torch.bfloat16)
        yield
    finally:
        for p, data in reversed(saved):
            p.data = data


@contextlib.contextmanager
def inference_precision(
    dtype: torch.dtype, device: str | torch.device, model: nn.Module | None = None
) -> Iterator[None]:
    """Run the enclosed model calls in ``dtype`` on ``device``: bf16 by autocast, fp32 as is.

    With ``model`` given, the precision groups it declares (``precision_groups()``) decide what
    keeps float32 inside the region (``sensitive_modules``); a model that declares none is refused.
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
    keep = sensitive_modules(model) if model is not None else {"fp32": [], "bf16_out": [], "fp32_out": []}
    with (
        fp32_modules(keep["fp32"], device),
        bf16_trunks(head_trunks(model) if model is not None else []),
        bf16_weights(keep["bf16_out"] + keep["fp32_out"]),
        fp32_modules(keep["bf16_out"], device, inside=True, out=torch.bfloat16),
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
