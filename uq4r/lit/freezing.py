"""Fine-tuning variants: a frozen backbone, optionally with its last blocks trainable (``train.freeze_backbone``)."""

from __future__ import annotations

import os
import sys
from typing import TYPE_CHECKING, Any, cast

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback
from omegaconf import DictConfig
from torch import nn

if TYPE_CHECKING:
    from uq4r.lit.module import UQ4RModule

__all__ = ["FrozenBackboneEval", "apply_freezing", "freeze_backbone", "is_primary_process"]


def is_primary_process() -> bool:
    """False in DDP / SLURM ranks other than 0: only rank 0 checks, locks and writes the run folder."""
    for var in ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID"):
        v = os.environ.get(var, "")
        if v.isdigit() and int(v) > 0:
            return False
    return True


class FrozenBackboneEval(Callback):
    """Keep a wholly frozen backbone in eval mode (Lightning switches the module to train mode each epoch)."""

    def on_train_batch_start(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        cast("UQ4RModule", pl_module).model.backbone.eval()  # the callback is only attached to a UQ4RModule


def apply_freezing(cfg: DictConfig, module: UQ4RModule) -> None:
    """``train.freeze_backbone`` / ``train.unfreeze_last_blocks``: frozen parameters leave the optimizer (requires_grad off)."""
    t = cfg.train
    if not t.get("freeze_backbone", False):
        return
    frozen, trainable = freeze_backbone(module.model.backbone, int(t.get("unfreeze_last_blocks", 0) or 0))
    if trainable == 0:
        module.model.backbone.eval()
    if is_primary_process():
        print(
            f"uq4r train: backbone frozen ({frozen:,} parameters; {trainable:,} trainable in its last "
            f"{int(t.get('unfreeze_last_blocks', 0) or 0)} blocks)",
            file=sys.stderr,
        )


def _block_lists(backbone: nn.Module) -> list[nn.ModuleList]:
    return [m for n, m in backbone.named_children() if isinstance(m, nn.ModuleList) and n.endswith("blocks")]


def freeze_backbone(backbone: nn.Module, unfreeze_last_blocks: int = 0) -> tuple[int, int]:
    """Freeze the backbone but its last ``unfreeze_last_blocks`` blocks (+ final norm) -> (frozen, trainable) counts.

    VGGT's frame and global block lists each keep their last N blocks. Parameters that were
    frozen already (VGGT's mask token) stay frozen.
    """
    n = int(unfreeze_last_blocks)
    if n < 0:
        raise ValueError(f"train.unfreeze_last_blocks must be >= 0, got {n}")
    was = {id(p): p.requires_grad for p in backbone.parameters()}
    for p in backbone.parameters():
        p.requires_grad_(False)
    if n:
        lists = _block_lists(backbone)
        if not lists:
            raise ValueError(f"train.unfreeze_last_blocks: {type(backbone).__name__} has no block list to unfreeze")
        depth = min(len(b) for b in lists)
        if n > depth:
            raise ValueError(f"train.unfreeze_last_blocks={n} but {type(backbone).__name__} has {depth} blocks")
        keep = [blk for b in lists for blk in b[len(b) - n :]]
        norm = getattr(backbone, "norm", None)
        keep += [norm] if isinstance(norm, nn.Module) else []
        for m in keep:
            for p in m.parameters():
                p.requires_grad_(was[id(p)])
    trainable = sum(p.numel() for p in backbone.parameters() if p.requires_grad)
    total = sum(p.numel() for p in backbone.parameters())
    return total - trainable, trainable
