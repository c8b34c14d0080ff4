"""Output activations picked by name: re-exported from ``uq4r.layers.activations`` (the one table)."""

from __future__ import annotations

from uq4r.layers.activations import ACTIVATIONS, expp1, get_activation, inv_log

__all__ = ["ACTIVATIONS", "get_activation", "inv_log", "expp1"]
