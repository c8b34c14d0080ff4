"""GEMM epilogues fused by oneDNN for bf16 inference on CPU: linear (+ bias), + GELU / ReLU, + residual add.

In a bf16 region on CPU the width-256 decoder spent a fifth of its time outside the GEMMs
(a separate GELU pass over every (Q, 4D) hidden tile and a residual add over every (Q, D)
one, docs/precision.md); oneDNN applies both as post-ops of the GEMM while its output tile is
still in cache. Even with no post-op, oneDNN adds the bias in its epilogue, where ``addmm``
first copies the bias into every output row (a tenth of the bf16 decoder's copies). The fused
path runs only when it computes what the plain one does: CPU, bf16 input *and* bf16 weights
(weights cast once, ``uq4r.runtime.precision``), no autograd recording, no autocast; everywhere else
the plain ops run (training, fp32, CUDA, autocast regions).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["fusable", "linear_bias", "linear_gelu", "linear_add", "linear_of_concat", "run_layers"]

# oneDNN's fused linear (the op torch.compile's CPU backend emits): absent in builds without mkldnn
_FUSED_OP: Any = getattr(torch.ops.mkldnn, "_linear_pointwise", None) if torch.backends.mkldnn.is_available() else None


def fusable(x: Tensor, linear: nn.Linear) -> bool:
    """True when ``linear(x)``'s epilogue may run fused: CPU, bf16 input and weight, no grad, no autocast."""
    return (
        _FUSED_OP is not None
        and x.device.type == "cpu"
        and x.dtype == torch.bfloat16
        and linear.weight.dtype == torch.bfloat16
        and not torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")
    )


def _flat(x: Tensor) -> Tensor:
    """(..., C) -> contiguous (N, C): oneDNN's linear takes a 2-D input."""
    return x.reshape(-1, x.shape[-1]).contiguous()


def _pointwise(x: Tensor, layer: nn.Linear, attr: str) -> Tensor:
    """x (..., in) -> oneDNN's linear with post-op ``attr`` ("none", "relu", exact "gelu") (..., out); call where fusable."""
    y = _FUSED_OP(_flat(x), layer.weight, layer.bias, attr, [], "none" if attr == "gelu" else "")
    return y.reshape(*x.shape[:-1], y.shape[-1])


def linear_bias(x: Tensor, layer: nn.Linear) -> Tensor:
    """x (..., in) -> layer(x) (..., out); the bias added in the GEMM epilogue on CPU bf16 inference."""
    return _pointwise(x, layer, "none") if fusable(x, layer) else layer(x)


def run_layers(layers: list[nn.Module], x: Tensor) -> Tensor:
    """x through ``layers`` in order; a Linear followed by a ReLU or an exact GELU runs as one fused op where fusable."""
    i = 0
    while i < len(layers):
        layer = layers[i]
        nxt = layers[i + 1] if i + 1 < len(layers) else None
        act = (
            "relu"
            if isinstance(nxt, nn.ReLU)
            else "gelu"
            if isinstance(nxt, nn.GELU) and nxt.approximate == "none"
            else None
        )
        if isinstance(layer, nn.Linear) and act is not None and fusable(x, layer):
            x = _pointwise(x, layer, act)
            i += 2
            continue
        x = layer(x)
        i += 1
    return x


def linear_gelu(x: Tensor, linear: nn.Linear) -> Tensor:
    """x (..., in) -> GELU(linear(x)) (..., out), exact (erf) GELU; fused on CPU bf16 inference."""
    if fusable(x, linear):
        return _pointwise(x, linear, "gelu")
    h = linear(x)
    # in place when nothing records the graph: one (..., out) buffer instead of two
    return F.gelu(h) if torch.is_grad_enabled() and h.requires_grad else torch.ops.aten.gelu_(h)


def linear_add(x: Tensor, linear: nn.Linear, residual: Tensor) -> Tensor:
    """x (..., in), residual (..., out) -> linear(x) + residual (..., out); fused on CPU bf16 inference."""
    if fusable(x, linear) and residual.dtype == torch.bfloat16:
        y = _FUSED_OP.binary(_flat(x), _flat(residual), linear.weight, linear.bias, "add")
        return y.reshape(residual.shape)
    y = linear(x)
    # added in place into the fresh output (autograd-safe: a matmul's backward keeps its inputs,
    # not its output), saving one (..., out) buffer
    y += residual
    return y


def linear_of_concat(lin: nn.Linear, a: Tensor, b: Tensor) -> Tensor:
    """a (..., Ca), b (..., Cb) -> lin(cat([a, b], -1)) (..., out) as two accumulating GEMMs (no concatenated copy).

    On CPU bf16 inference the bias and the second product are the first GEMM's epilogue
    (oneDNN's binary add), where two ``addmm`` calls copied the bias into every row and then the
    first product into a new output.
    """
    ca = a.shape[-1]
    if fusable(a, lin) and b.dtype == torch.bfloat16:
        wa, wb = lin.weight[:, :ca].contiguous(), lin.weight[:, ca:].contiguous()
        part = _FUSED_OP(_flat(b), wb, lin.bias, "none", [], "")
        return _FUSED_OP.binary(_flat(a), part, wa, None, "add").reshape(*a.shape[:-1], -1)
    out = torch.addmm(lin.bias, a.reshape(-1, ca), lin.weight[:, :ca].t())
    out = torch.addmm(out, b.reshape(-1, b.shape[-1]), lin.weight[:, ca:].t())
    return out.reshape(*a.shape[:-1], -1)
