"""``uq4r train CONFIG --dry-run``: build everything a run builds, train nothing, print what was built.

The model is built on the meta device (no memory, no initialization: the paper's DA3-Giant
model takes a second), so ``model.<part>.weights`` files are checked by keys and shapes only.
Every dataset reader is built over its root and one sample is drawn from each member, so a
wrong root or reader argument fails here, naming the member and the key, before any queue
wait. Without data roots (``uq4r_paper``) the configs train on the procedural generator.
"""

from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig

from uq4r.config import to_dict
from uq4r.errors import UserError

__all__ = ["part_counts", "dry_run"]

_PARTS = {
    "backbone": ("backbone",),
    "decoder": ("pyramid", "fusion", "decoder", "position", "refiner"),
    "heads": ("heads", "dense_heads"),
    "camera head": ("camera_head",),
}


def part_counts(model: torch.nn.Module) -> dict[str, tuple[int, int]]:
    """{part: (parameters, trainable parameters)} for backbone, decoder, heads and camera head (meta-safe)."""
    out: dict[str, tuple[int, int]] = {}
    seen: set[str] = set()
    for part, children in _PARTS.items():
        ps = [
            p
            for c in children
            if isinstance(getattr(model, c, None), torch.nn.Module)
            for p in getattr(model, c).parameters()
        ]
        seen.update(children)
        out[part] = (sum(p.numel() for p in ps), sum(p.numel() for p in ps if p.requires_grad))
    rest = [p for n, m in model.named_children() if n not in seen for p in m.parameters()]
    if rest:
        out["other"] = (sum(p.numel() for p in rest), sum(p.numel() for p in rest if p.requires_grad))
    return out


def _build_members(cfg: DictConfig) -> dict[str, Any]:
    """Every training data set, built one by one so that all broken members are named at once."""
    from uq4r.registry import DATASETS

    nodes = cfg.data.train.datasets
    built, problems = {}, []
    for key, node in nodes.items():
        if node is None:
            continue
        try:
            built[key] = DATASETS.build(to_dict(node))
        except Exception as err:  # a reader's own error type names the problem; keep them all
            problems.append(f"data.train.datasets.{key} ({node.get('name')}): {type(err).__name__}: {err}")
    if problems:
        raise UserError("dry run: data sets that do not build: " + " | ".join(problems))
    if not built:
        raise UserError("dry run: no training data set configured (data.train.datasets is empty)")
    return built


def _describe_sample(sample: dict[str, Any]) -> str:
    images = sample.get("images")
    shape = "x".join(str(s) for s in images.shape) if isinstance(images, torch.Tensor) else "?"
    q = sample.get("query_uv")
    nq = int(q.shape[0]) if isinstance(q, torch.Tensor) else 0
    return f"images {shape}, {nq} queries"


def dry_run(cfg: DictConfig) -> str:
    """Build model (meta device), loss, optimizer groups, strategy and every data set; draw one sample each -> report."""
    from lightning.pytorch.strategies import StrategyRegistry

    from uq4r.data.sample import validate_sample
    from uq4r.lit.datamodule import StepMixture
    from uq4r.lit.freezing import apply_freezing
    from uq4r.lit.module import UQ4RModule
    from uq4r.lit.validate import validate_train_config

    validate_train_config(cfg)
    lines = [f"uq4r train --dry-run: {cfg.get('name', 'uq4r')} (nothing is trained or written)"]
    with torch.device("meta"):
        module = UQ4RModule(cfg)
    apply_freezing(cfg, module)
    model = module.model
    for r in getattr(model, "published_weights", []):
        lines.append(f"weights: {r.line()}")
    lines.append("parameters (total / trainable):")
    counts = part_counts(model)
    for part, (n, tr) in counts.items():
        lines.append(f"  {part:<12} {n:>15,} / {tr:,}")
    total = sum(n for n, _ in counts.values())
    lines.append(f"  {'total':<12} {total:>15,} / {sum(t for _, t in counts.values()):,}")
    lines.append("loss terms (weight x outer; per-dataset overrides):")
    for key, term in module.loss.term_items():
        ov = f"; {dict(term.overrides)}" if getattr(term, "overrides", None) else ""
        lines.append(f"  {key:<18} {term.weight:g} x {module.loss.outer.get(key, 1.0):g}{ov}")
    opt = module.configure_optimizers()["optimizer"]
    lines.append(f"optimizer {type(opt).__name__} groups:")
    for g in opt.param_groups:
        lines.append(
            f"  {g.get('name', '?'):<10} lr {g.get('initial_lr', g['lr']):.3g}  {sum(p.numel() for p in g['params']):,} parameters"
        )
    t = cfg.train
    known = set(StrategyRegistry.available_strategies()) | {
        "auto",
        "ddp",
        "fsdp",
        "deepspeed",
        "ddp_spawn",
        "single_device",
        "dp",
    }
    if str(t.strategy) not in known:
        raise UserError(f"train.strategy '{t.strategy}' is not a Lightning strategy; known: {sorted(known)}")
    devices = t.devices
    world = int(t.num_nodes) * (int(devices) if str(devices).lstrip("-").isdigit() and int(devices) > 0 else 1)
    lines.append(
        f"strategy {t.strategy}, precision {t.precision}, accelerator {t.accelerator}, devices {devices} x "
        f"{t.num_nodes} node(s): global batch {int(cfg.data.batch_size) * world} "
        f"({cfg.data.batch_size} per device{'' if str(devices).isdigit() else ', devices not a count'})"
    )
    members = _build_members(cfg)
    weights = {k: v for k, v in dict(cfg.data.train.get("weights") or {}).items() if k in members}
    mix = StepMixture(members, weights, length=1, seed=int(cfg.seed))
    lines.append("data mixture (sampling probability; one sample drawn from each member):")
    for name, prob, ds in zip(mix.names, mix.probs.tolist(), mix.datasets):
        try:
            sample = ds[0]
            validate_sample(sample)
        except Exception as err:
            raise UserError(
                f"dry run: data.train.datasets.{name}: its first sample fails: {type(err).__name__}: {err}"
            ) from err
        lines.append(f"  {name:<18} p={prob:.3f}  {len(ds):>8,} clips  {_describe_sample(sample)}")
    if cfg.data.get("val"):
        from uq4r.registry import DATASETS

        val = DATASETS.build(to_dict(cfg.data.val))
        lines.append(f"  val: {cfg.data.val.get('name')} ({len(val):,} clips)")
    lines.append(f"steps {t.max_steps:,}, warm-up {t.warmup_steps:,}, grad clip {t.grad_clip}; dry run OK")
    return "\n".join(lines)
