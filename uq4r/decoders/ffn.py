"""The query decoder's feed-forward block: ``uq4r.layers.ffn.Mlp`` (Linear -> GELU -> Linear, timm ``Mlp`` keys).

``FFN(dim, hidden, out_dim)`` is the shared MLP under the name the decoders use; see
``Mlp`` for the in-place GELU that saves one (Q, hidden) buffer per tile at inference.
"""

from __future__ import annotations

from uq4r.layers.ffn import Mlp as FFN

__all__ = ["FFN"]
