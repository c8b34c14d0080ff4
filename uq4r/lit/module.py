"""LightningModule composed from a config: model + weighted loss terms + the paper's optimizer.

Optimizer (supplementary table): AdamW (0.9, 0.999), eps 1e-10, weight decay 1e-3, the
backbone at ``backbone_lr_mult`` (0.1) x the new modules' learning rate, linear warm-up
then cosine decay to ``min_lr``. Gradient clipping (global norm 1) and precision are
Trainer settings (see ``uq4r.lit.trainer.build_trainer``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from omegaconf import DictConfig, OmegaConf

from uq4r._version import __version__
from uq4r.config import to_dict
from uq4r.factory import create_model
from uq4r.geometry import pixel_to_normalized
from uq4r.lit.diagnostics import FlowCollapseMonitor, flow_stats, log_at_step, term_grad_norms
from uq4r.losses.base import QuerySet, TotalLoss

__all__ = ["UQ4RModule", "warmup_cosine"]


def warmup_cosine(step: int, warmup: int, total: int, min_ratio: float, time_fraction: float = 0.0) -> float:
    """LR multiplier: linear warm-up over ``warmup`` steps, cosine decay to ``min_ratio`` at ``total``.

    ``time_fraction`` (elapsed / wall-clock budget) advances the decay when a time budget,
    not the step count, will end the run, so a slower machine still anneals.
    """
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    if total <= warmup and time_fraction <= 0:
        return 1.0
    p = min(1.0, max((step - warmup) / max(1, total - warmup), time_fraction))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * p))


class UQ4RModule(pl.LightningModule):
    """Training wrapper: ``training_step`` encodes the clip once and decodes every sampled query."""

    def __init__(self, config: DictConfig | Mapping[str, Any]) -> None:
        super().__init__()
        cfg = config if isinstance(config, DictConfig) else OmegaConf.create(dict(config))
        self.cfg = cfg
        # hparams as plain YAML so Lightning's own checkpoint carries the resolved config too
        self.save_hyperparameters({"config_yaml": OmegaConf.to_yaml(cfg, resolve=True)})
        self.model = create_model(cfg)
        loss_cfg = to_dict(cfg.loss) if "loss" in cfg else {}
        self.loss = TotalLoss(**loss_cfg).prepare(self.model)  # heads must provide what the terms read
        self.uniform_queries = int(cfg.train.get("uniform_depth_queries", 0) or 0) if "train" in cfg else 0
        if self.uniform_queries < 0:
            raise ValueError(f"train.uniform_depth_queries must be >= 0, got {self.uniform_queries}")
        wanted = self.loss.query_sets()
        if "uniform" in wanted and self.uniform_queries == 0:
            raise ValueError(
                "a loss term reads the 'uniform' query set but train.uniform_depth_queries is 0; set it (e.g. 1024)"
            )
        self.depth_images = int(OmegaConf.select(cfg, "data.train.depth_images.num", default=0) or 0)
        if "images" in wanted and not self.depth_images:
            raise ValueError(
                "a loss term reads the 'images' set but data.train.depth_images.num is 0; set it "
                "(e.g. {num: 4, dataset: {name: synthetic, num_views: 1, ...}})"
            )
        if self.depth_images and "images" not in wanted:
            raise ValueError(
                "data.train.depth_images draws extra images but no loss term reads them: add a dense depth term "
                "with queries: images (e.g. loss.terms.dense_depth_images={name: dense_depth_silog, queries: images})"
            )
        unknown = sorted(wanted - {"uniform", "images"})
        if unknown:
            raise ValueError(f"loss terms read unknown query set(s) {unknown}; known: 'sampled', 'uniform', 'images'")
        self._uniform_heads = [h for h, src in self.model.head_inputs.items() if not src.needs_qc]
        t = cfg.get("train", {})
        self.grad_norm_every = int(t.get("grad_norm_every", 0) or 0)
        self.collapse = FlowCollapseMonitor()
        if self.uniform_queries and not self._uniform_heads:
            raise ValueError("train.uniform_depth_queries needs a head that reads q_s (the depth head)")

    # -- steps ----------------------------------------------------------------------------
    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Encode the clip once, decode every sampled query, weigh the loss terms -> (total, logs)."""
        enc = self.model.encode(batch["images"])
        out = self.model.query(enc, batch["query_uv"], batch["query_s"], batch["query_t"])
        extra: list[QuerySet] = []
        if self.uniform_queries and "uniform" in self.loss.query_sets():
            uv, s = self.uniform_query_set(batch)
            out_u = self.model.query(enc, uv, s, s, heads=self._uniform_heads)  # q_s heads only: no cross-attention
            extra.append(QuerySet("uniform", out_u, {**batch, "query_uv": uv, "query_s": s, "query_t": s}))
        if self.depth_images:  # __init__ checked that a term reads them
            extra.append(self.depth_image_set(batch))
        total, logs = self.loss(out, enc, batch, extra)
        logs.update(flow_stats(out, batch))
        return total, logs

    def depth_image_set(self, batch: dict) -> QuerySet:
        """batch["depth_images"] {images (B, N, 3, H, W), depth/depth_valid (B, N, H, W)} -> the ``images`` QuerySet.

        Each extra image is encoded as its own one-view clip (no cross-view attention between
        unrelated scenes), dense heads only; the dense terms read them as B * N samples.
        """
        if "depth_images" not in batch:
            raise KeyError(
                "data.train.depth_images is set but the batch has no 'depth_images' (built by the datamodule)"
            )
        # (B, N, ...) -> (B * N, 1, ...): clip-major, as TotalLoss averages them back per clip
        one_view = {k: v.flatten(0, 1)[:, None] for k, v in batch["depth_images"].items()}
        enc = self.model.encode(one_view["images"], dense_only=True)
        depth = {"depth": one_view["depth"], "depth_valid": one_view["depth_valid"]}
        return QuerySet("images", None, depth, enc)  # no per-query outputs: its terms read enc.dense

    def uniform_query_set(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel-centre queries spread uniformly over every view -> uv (B, N, 2), s (B, N).

        Depth ground truth is dense, so depth need not be learned only where the dataset put
        its queries (half on moving objects, near the image centre): that bias teaches a
        position prior. Drawn from a generator seeded by the step so resumed runs repeat them.
        """
        B, T, _, H, W = batch["images"].shape
        n = self.uniform_queries
        g = torch.Generator().manual_seed(int(self.cfg.get("seed", 0)) * 1_000_003 + int(self.global_step))
        idx = torch.randint(0, T * H * W, (B, n), generator=g)
        s = idx // (H * W)
        pix = idx % (H * W)
        xy = torch.stack([pix % W, pix // W], dim=-1).float()
        uv = pixel_to_normalized(xy, H, W)
        device = batch["images"].device
        return uv.to(device), s.to(device)

    def _step(self, batch: dict, stage: str) -> torch.Tensor:
        total, logs = self.compute_loss(batch)
        self.last_terms = {k: v.detach() for k, v in logs.items()}  # read by the non-finite guard in lit/callbacks.py
        bs = batch["images"].shape[0]
        if stage == "train" and self.grad_norm_every and self.global_step % self.grad_norm_every == 0:
            # one extra backward through the backbone (shared by every term) per term; written at this step
            # only (self.log would repeat the value at every step until the next computation)
            norms = term_grad_norms(self.loss.last_weighted, self.model.backbone.parameters())
            log_at_step(self, {f"train/{k}": v for k, v in norms.items()})
        # after warm-up only: the first steps of any run shrink every output
        if (
            stage == "train"
            and "diag/flow_mag_pred" in logs
            and self.global_step >= int(self.cfg.train.get("warmup_steps", 0))
            and self.global_step % max(1, int(self.cfg.train.log_every)) == 0
        ):
            self.collapse.update(
                int(self.global_step), float(logs["diag/flow_mag_pred"]), float(logs["diag/flow_mag_true"])
            )
        self.log(f"{stage}/loss", total.detach(), prog_bar=True, batch_size=bs, sync_dist=stage != "train")
        self.log_dict({f"{stage}/{k}": v.detach() for k, v in logs.items()}, batch_size=bs, sync_dist=stage != "train")
        return total

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        """One optimization step on a collated batch -> total loss."""
        return self._step(batch, "train")

    def validation_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        """Validation loss on held-out clips."""
        return self._step(batch, "val")

    def on_before_optimizer_step(self, optimizer) -> None:
        """Log the global gradient norm and the factor by which clipping (train.grad_clip) will scale it."""
        if self.global_step % max(1, int(self.cfg.train.log_every)) != 0:
            return
        grads = [p.grad for p in self.parameters() if p.grad is not None]
        if not grads:
            return
        norm = torch.nn.utils.get_total_norm(grads).detach()
        clip = float(self.cfg.train.get("grad_clip") or 0.0)
        factor = torch.clamp(clip / norm.clamp_min(1e-12), max=1.0) if clip > 0 else torch.ones(())
        log_at_step(self, {"diag/grad_norm_total": norm, "diag/clip_factor": factor})  # computed on this step only

    # -- optimizer ------------------------------------------------------------------------
    def configure_optimizers(self):
        """AdamW with a 0.1x backbone group and per-step warm-up + cosine schedule."""
        t = self.cfg.train
        lr = float(t.lr)
        backbone = [p for p in self.model.backbone.parameters() if p.requires_grad]
        ids = {id(p) for p in backbone}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in ids]
        groups = [{"params": rest, "lr": lr, "name": "new"}]
        if backbone:
            groups.append({"params": backbone, "lr": lr * float(t.backbone_lr_mult), "name": "backbone"})
        # fused: one kernel over all tensors instead of ~10 ops per parameter (same update rule;
        # the optimizer-step timing is in docs/small_scale.md)
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point for g in groups for p in g["params"])
        opt = torch.optim.AdamW(
            groups, betas=tuple(t.betas), eps=float(t.eps), weight_decay=float(t.weight_decay), fused=fused or None
        )
        total = int(t.max_steps)
        warm = int(t.warmup_steps)
        min_ratio = float(t.min_lr) / lr if lr > 0 else 0.0
        budget_s = float(t.time_budget_minutes) * 60 if t.get("time_budget_minutes") else None
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: warmup_cosine(s, warm, total, min_ratio, self._time_fraction(budget_s))
        )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def on_train_start(self) -> None:
        """Start the wall clock that a time-budgeted schedule reads."""
        self._t0 = time.monotonic()

    def _time_fraction(self, budget_s: float | None) -> float:
        if not budget_s or not hasattr(self, "_t0"):
            return 0.0
        return min(1.0, (time.monotonic() - self._t0) / budget_s)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Keep the resolved config and version beside Lightning's state (uq4r.io.checkpoint format)."""
        checkpoint["config_yaml"] = OmegaConf.to_yaml(self.cfg, resolve=True)
        checkpoint["uq4r_version"] = __version__
