"""Output activations picked by name (VGGT style): ``inv_log``, ``exp``, ``expp1``, ``identity``."""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

__all__ = ["ACTIVATIONS", "get_activation", "inv_log", "expp1"]


def inv_log(x: Tensor) -> Tensor:
    """sign(x) * (exp(|x|) - 1): the paper's target-point parameterization."""
    return torch.sign(x) * torch.expm1(x.abs())


def expp1(x: Tensor) -> Tensor:
    """1 + exp(x): confidence from a logit."""
    return 1.0 + torch.exp(x)


ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "identity": lambda x: x,
    "inv_log": inv_log,
    "exp": torch.exp,
    "expp1": expp1,
    "softplus": torch.nn.functional.softplus,
    "sigmoid": torch.sigmoid,
}


def get_activation(name: str) -> Callable[[Tensor], Tensor]:
    """The activation registered as ``name``; KeyError lists the valid names."""
    if name not in ACTIVATIONS:
        raise KeyError(f"unknown activation '{name}'; valid: {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]
