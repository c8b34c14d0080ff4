"""Element-wise activations picked by name (VGGT style): one table for every head."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F

__all__ = ["ACTIVATIONS", "get_activation", "inv_log", "expp1"]


def inv_log(x: Tensor) -> Tensor:
    """sign(x) * (exp(|x|) - 1), any shape: the paper's target-point parameterization."""
    return torch.sign(x) * torch.expm1(x.abs())


def expp1(x: Tensor) -> Tensor:
    """1 + exp(x), any shape: confidence from a logit."""
    return 1.0 + torch.exp(x)


def _identity(x: Tensor) -> Tensor:
    return x


# "linear" is VGGT's spelling of the identity; both names stay valid.
ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "identity": _identity,
    "linear": _identity,
    "relu": F.relu,
    "inv_log": inv_log,
    "exp": torch.exp,
    "expp1": expp1,
    "softplus": F.softplus,
    "sigmoid": torch.sigmoid,
}


def get_activation(
    name: str, allowed: tuple[str, ...] | None = None, what: str = "activation"
) -> Callable[[Tensor], Tensor]:
    """The activation registered as ``name`` (shape-preserving); KeyError names ``what`` and the valid names.

    ``allowed`` restricts the choice to a subset of the table (a head that only
    supports some activations says so here instead of keeping its own table).
    """
    valid = tuple(ACTIVATIONS) if allowed is None else allowed
    if name not in valid or name not in ACTIVATIONS:
        raise KeyError(f"unknown {what} '{name}'; valid: {sorted(valid)}")
    return ACTIVATIONS[name]
