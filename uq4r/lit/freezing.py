"""Fine-tuning variants: a frozen backbone, optionally with its last blocks trainable (``train.freeze_backbone``)."""

from __future__ import annotations

import os
import sys
from typing import TYPE_CHECKING, Any, cast

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback
from omegaconf import DictConfig

if TYPE_CHECKING:
    from uq4r.lit.module import UQ4RModule

__all__ = ["FrozenBackboneEval", "apply_freezing", "is_primary_process"]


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
    from uq4r.io.weights import freeze_backbone

    frozen, trainable = freeze_backbone(module.model.backbone, int(t.get("unfreeze_last_blocks", 0) or 0))
    if trainable == 0:
        module.model.backbone.eval()
    if is_primary_process():
        print(
            f"uq4r train: backbone frozen ({frozen:,} parameters; {trainable:,} trainable in its last "
            f"{int(t.get('unfreeze_last_blocks', 0) or 0)} blocks)",
            file=sys.stderr,
        )
