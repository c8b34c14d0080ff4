"""Feed-forward blocks: GELU MLP (timm ``Mlp`` keys) and DINOv2's fused SwiGLU."""

from __future__ import annotations

from torch import Tensor, nn
from torch.nn import functional as F

from uq4r.layers.fused import linear_add, linear_gelu

__all__ = ["Mlp", "SwiGLUFused", "FFN_LAYERS", "make_ffn"]


class Mlp(nn.Module):
    """x (..., in) -> fc2(GELU(fc1(x))) (..., out); state-dict keys ``fc1.*`` / ``fc2.*`` as timm's Mlp.

    When no gradient is being recorded the GELU runs in place on fc1's output, so a call
    allocates one (..., hidden) buffer instead of two; freshly allocated multi-MB
    buffers are page-faulted in on every call on CPU, which cost more than the GELU. In bf16
    inference on CPU the GELU and a given ``residual`` add run fused into the GEMMs
    (``uq4r.layers.fused``).
    """

    def __init__(
        self, in_features: int, hidden_features: int, out_features: int | None = None, bias: bool = True
    ) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        """x (..., in) [, residual (..., out)] -> fc2(GELU(fc1(x))) [+ residual] (..., out)."""
        h = linear_gelu(x, self.fc1)
        return self.fc2(h) if residual is None else linear_add(h, self.fc2, residual)


class SwiGLUFused(nn.Module):
    """x (..., in) -> w3(silu(a) * b) with ``w12`` packing a|b (DINOv2 ``SwiGLUFFNFused`` layout and width)."""

    def __init__(self, in_features: int, hidden_features: int, bias: bool = True) -> None:
        super().__init__()
        # DINOv2 keeps the parameter count of a 4x MLP: 2/3 of the hidden width, rounded up to 8.
        hidden = (int(hidden_features * 2 / 3) + 7) // 8 * 8
        self.hidden_features = hidden
        self.w12 = nn.Linear(in_features, 2 * hidden, bias=bias)
        self.w3 = nn.Linear(hidden, in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        """x (..., in) -> (..., in)."""
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


FFN_LAYERS: dict[str, type[nn.Module]] = {"mlp": Mlp, "swiglu": SwiGLUFused}


def make_ffn(kind: str, dim: int, hidden: int, bias: bool = True) -> nn.Module:
    """A (..., dim) -> (..., dim) FFN of ``kind`` ('mlp' or 'swiglu') with ``hidden`` nominal width."""
    if kind not in FFN_LAYERS:
        raise ValueError(f"ffn_layer must be one of {sorted(FFN_LAYERS)}, got {kind!r}")
    return FFN_LAYERS[kind](dim, hidden, bias=bias)
