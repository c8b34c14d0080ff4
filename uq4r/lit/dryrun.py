"""``uq4r train CONFIG --dry-run``: build everything a run builds, train nothing, print what was built.

The model is built on the meta device (no memory, no initialization, so a paper-size model
builds at once), so ``model.<part>.weights`` files are checked by keys and shapes only.
Every dataset reader is built over its root and one sample is drawn from each member, so a
wrong root or reader argument fails here, naming the member and the key, before any queue
wait. Without data roots (``uq4r_paper``) the configs train on the procedural generator.
"""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch.strategies import StrategyRegistry
from omegaconf import DictConfig

from uq4r.config import to_dict
from uq4r.contracts import DenseHead, QueryHead, format_shape, shape_matches
from uq4r.data.sample import validate_sample
from uq4r.errors import UserError
from uq4r.io.weights import published_weights_skipped
from uq4r.lit.datamodule import StepMixture, collate, depth_images_source
from uq4r.lit.freezing import apply_freezing
from uq4r.lit.module import UQ4RModule
from uq4r.lit.validate import validate_train_config
from uq4r.registry import DATASETS

__all__ = ["FORWARD_MAX_PARAMETERS", "part_counts", "forward_check", "dry_run"]

# above this the forward check would build and run a paper-size model on the CPU (minutes, GBs): skipped
FORWARD_MAX_PARAMETERS = 150_000_000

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


def _head_problem(name: str, head: Any, args: tuple, got: Any) -> str | None:
    """Why one call of head ``name`` does not match its ``provides()`` (keys, shapes over B, Q / B, T), or None."""
    if not isinstance(head, (QueryHead, DenseHead)):
        return None  # the camera head (a list of per-step encodings) and undeclared plugin heads
    try:
        declared = head.provides()
    except NotImplementedError:
        return None
    out = {name: got} if isinstance(got, torch.Tensor) else dict(got)
    if set(out) != set(declared):
        return (
            f"returns the keys {sorted(out)} but declares {sorted(declared)} in provides(); make forward and "
            "provides() agree"
        )
    first = args[0]
    if isinstance(head, QueryHead):
        sizes = {"B": int(first.shape[0]), "Q": int(first.shape[1])}  # query features (B, Q, dim)
    else:
        sizes = {"B": int(first[0].shape[0]), "T": int(first[0].shape[2])}  # pyramid levels (B, D, T, h, w)
    for key, shape in declared.items():
        if not shape_matches(shape, out[key].shape, dict(sizes)):
            bound = ", ".join(f"{k}={v}" for k, v in sizes.items())
            return (
                f"returns '{key}' of shape {tuple(out[key].shape)} but declares {format_shape(shape)} ({bound}); "
                f"fix its forward (e.g. squeeze the last dim) or its provides()"
            )
    return None


def forward_check(cfg: DictConfig, sample: dict[str, Any]) -> list[str]:
    """One forward + backward training pass on one sample (batch of 1) with the real model -> report lines.

    Every head call is held to the head's ``provides()``; the first mismatch raises a UserError
    naming the head, its config node, the key and both shapes. The loss must be finite.
    """
    torch.manual_seed(int(cfg.get("seed", 0)))
    with published_weights_skipped():  # the meta build checked the weights files; values do not matter here
        module = UQ4RModule(cfg)
    apply_freezing(cfg, module)
    module.train()
    model = module.model
    problems: list[str] = []
    calls: dict[str, int] = {}

    def hook(name: str, where: str):
        label = name if where == "heads" else f"{where}.{name}"

        def run(mod: torch.nn.Module, args: tuple, got: Any) -> None:
            calls[label] = calls.get(label, 0) + 1
            why = _head_problem(name, mod, args, got)
            if why and not problems:
                problems.append(f"head '{name}' ({where}.{name}: {cfg.model[where][name].get('name')}) {why}")

        return run

    handles = [h.register_forward_hook(hook(n, "heads")) for n, h in model.heads.items()]
    handles += [h.register_forward_hook(hook(n, "dense_heads")) for n, h in model.dense_heads.items()]
    batch = collate([sample])
    try:
        total, _ = module.compute_loss(batch)
        if problems:
            raise UserError(f"dry run: {problems[0]}")
        if not bool(torch.isfinite(total.detach()).all()):
            raise UserError(f"dry run: the loss of the first batch is {float(total.detach()):g}, not finite")
        total.backward()
    except (RuntimeError, ValueError, KeyError, IndexError, TypeError) as err:
        if isinstance(err, UserError):
            raise
        if problems:  # a head broke its declaration: that, not what it broke downstream (a loss's shape check)
            raise UserError(f"dry run: {problems[0]}") from err
        raise UserError(
            f"dry run: the forward/backward pass on one batch fails: {type(err).__name__}: {' '.join(str(err).split())}"
        ) from err
    finally:
        for h in handles:
            h.remove()
    trainable = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    no_grad = [n for n, p in trainable if p.grad is None]
    images = batch["images"]
    lines = [
        f"forward + backward on one batch (1 clip, {images.shape[1]} views {images.shape[3]}x{images.shape[4]}, "
        f"{batch['query_uv'].shape[1]} queries): loss {float(total.detach()):.4g}",
        "  heads match their declarations: "
        + ", ".join(f"{n} ({calls.get(n, 0)} call{'s' if calls.get(n, 0) != 1 else ''})" for n in calls),
        f"  gradients: {len(trainable) - len(no_grad)} of {len(trainable)} trainable tensors"
        + (f"; none for {no_grad[:4]}{' ...' if len(no_grad) > 4 else ''}" if no_grad else ""),
    ]
    return lines


def _model_lines(module: UQ4RModule) -> tuple[list[str], int]:
    """Weights files, parameter counts per part, loss terms and optimizer groups -> (report lines, total parameters)."""
    model = module.model
    lines = [f"weights: {r.line()}" for r in getattr(model, "published_weights", [])]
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
    return lines, total


def _strategy_line(cfg: DictConfig) -> str:
    """The strategy, precision, devices and global batch; UserError for a strategy Lightning does not know."""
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
    return (
        f"strategy {t.strategy}, precision {t.precision}, accelerator {t.accelerator}, devices {devices} x "
        f"{t.num_nodes} node(s): global batch {int(cfg.data.batch_size) * world} "
        f"({cfg.data.batch_size} per device{'' if str(devices).isdigit() else ', devices not a count'})"
    )


def _data_lines(cfg: DictConfig) -> tuple[list[str], StepMixture]:
    """Build the training mixture and draw one checked sample from each member -> (report lines, the mixture)."""
    members = _build_members(cfg)
    weights = {k: v for k, v in dict(cfg.data.train.get("weights") or {}).items() if k in members}
    mix = StepMixture(members, weights, length=1, seed=int(cfg.seed), depth_images=depth_images_source(cfg.data.train))
    lines = ["data mixture (sampling probability; one sample drawn from each member):"]
    for name, prob, ds in zip(mix.names, mix.probs.tolist(), mix.datasets):
        try:
            sample = ds[0]
            validate_sample(sample)
        except Exception as err:
            raise UserError(
                f"dry run: data.train.datasets.{name}: its first sample fails: {type(err).__name__}: {err}"
            ) from err
        lines.append(f"  {name:<18} p={prob:.3f}  {len(ds):>8,} clips  {_describe_sample(sample)}")
    return lines, mix


def _forward_lines(cfg: DictConfig, mix: StepMixture, total: int) -> list[str]:
    """The forward + backward check on the first member's first sample, or why it is skipped."""
    if total > FORWARD_MAX_PARAMETERS:
        return [
            f"forward + backward check skipped: {total:,} parameters exceed {FORWARD_MAX_PARAMETERS:,} "
            "(a CPU dry run would build and run the full model)"
        ]
    first = mix.datasets[0][0]
    if mix.depth_images is not None:  # the step's extra single-view depth images, as training draws them
        first["depth_images"] = mix.extra_depth_images(0)
    return forward_check(cfg, first)


def dry_run(cfg: DictConfig) -> str:
    """Build model (meta device), loss, optimizer groups, strategy and every data set; draw one sample each -> report."""
    validate_train_config(cfg)
    lines = [f"uq4r train --dry-run: {cfg.get('name', 'uq4r')} (nothing is trained or written)"]
    with torch.device("meta"):
        module = UQ4RModule(cfg)
    apply_freezing(cfg, module)
    model_lines, total = _model_lines(module)
    lines += model_lines
    lines.append(_strategy_line(cfg))
    data_lines, mix = _data_lines(cfg)
    lines += data_lines
    lines += _forward_lines(cfg, mix, total)
    if cfg.data.get("val"):
        val = DATASETS.build(to_dict(cfg.data.val))
        lines.append(f"  val: {cfg.data.val.get('name')} ({len(val):,} clips)")
    t = cfg.train
    lines.append(f"steps {t.max_steps:,}, warm-up {t.warmup_steps:,}, grad clip {t.grad_clip}; dry run OK")
    return "\n".join(lines)
