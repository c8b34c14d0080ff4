"""The query decoder's feed-forward block: Linear -> GELU -> Linear with timm ``Mlp``'s parameter names."""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["FFN"]


class FFN(nn.Module):
    """x (..., dim) -> fc2(GELU(fc1(x))) (..., out_dim); state-dict keys ``fc1.*`` / ``fc2.*`` as timm's Mlp.

    Per query this is most of the decoder's work. When no gradient is being recorded the
    GELU runs in place on fc1's output, so a tile allocates one (Q, hidden) buffer instead
    of two; freshly allocated multi-MB buffers are page-faulted in on every call on CPU,
    which cost more than the GELU itself.
    """

    def __init__(self, dim: int, hidden: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out_dim or dim)

    def forward(self, x: Tensor) -> Tensor:
        """x (..., dim) -> (..., out_dim)."""
        h = self.fc1(x)
        h = F.gelu(h) if torch.is_grad_enabled() and h.requires_grad else torch.ops.aten.gelu_(h)
        return self.fc2(h)
