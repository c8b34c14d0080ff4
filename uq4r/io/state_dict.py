"""Strict state-dict matching shared by checkpoints, published weights and parity fixtures.

``check_state_dict`` raises ``CheckpointError`` naming the first missing, unexpected and
wrong-shape keys before any parameter is touched; ``mismatched_keys`` lists the keys that one
state dict lacks, or holds in another shape, compared with another.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor, nn

__all__ = ["CheckpointError", "check_state_dict", "mismatched_keys"]


class CheckpointError(KeyError):
    """A checkpoint does not match the module it is loaded into (names the keys)."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


def mismatched_keys(own: Mapping[str, Tensor], sd: Mapping[str, Tensor]) -> list[str]:
    """Keys of ``own`` missing from or shaped differently in ``sd``, then keys of ``sd`` that ``own`` lacks."""
    return [k for k in own if k not in sd or tuple(sd[k].shape) != tuple(own[k].shape)] + [
        k for k in sd if k not in own
    ]


def check_state_dict(module: nn.Module, sd: Mapping[str, Tensor], source: str = "checkpoint") -> None:
    """Raise CheckpointError naming missing, unexpected and wrong-shape keys (no partial load)."""
    own = module.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    wrong = sorted(k for k in set(own) & set(sd) if tuple(own[k].shape) != tuple(sd[k].shape))
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        if unexpected:
            parts.append(
                f"unexpected keys ({len(unexpected)}): {unexpected[:10]}{' ...' if len(unexpected) > 10 else ''}"
            )
        if wrong:
            desc = [f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}" for k in wrong[:10]]
            parts.append(f"wrong shapes ({len(wrong)}): {desc}")
        raise CheckpointError(f"{source} does not match {type(module).__name__}: " + "; ".join(parts))
