"""Sweep specs: the YAML layout (see ``uq4r.sweep``), the grid of variants, each run's resolved config, validation."""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from uq4r.config import CONFIG_DIR, load_config, to_dict
from uq4r.eval.directions import higher_is_better as declared

__all__ = [
    "Variant",
    "Run",
    "SweepSpec",
    "expand",
    "load_spec",
    "metric_higher_is_better",
    "resolve_run_config",
    "validate",
]

_SPEC_KEYS = {
    "name",
    "base",
    "overrides",
    "axes",
    "variants",
    "seeds",
    "budget_minutes",
    "eval",
    "metrics",
    "labels",
    "lower_is_better",
    "higher_is_better",
    "slurm",
    "description",
    "steps",
    "reference",
    "confidence",
    "stats",
}
_EVAL_CLIP_KEYS = {
    "num_clips",
    "num_views",
    "height",
    "width",
    "num_tracks",
    "seed",
    "dynamic_fraction",
    "object_speed",
    "camera_motion",
}
_EVAL_CALL_KEYS = {"max_targets", "chunk_size", "depth_stride"}
_SLURM_KEYS = {
    "nodes",
    "gpus_per_node",
    "timeout_min",
    "partition",
    "cpus_per_task",
    "mem_gb",
    "constraint",
    "account",
    "additional",
    "cluster",
    "name",
}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass(frozen=True)
class Variant:
    """One table row: a name (folder-safe), a display label and its overrides."""

    name: str
    label: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Run:
    """One (variant, seed) training + evaluation in its own folder."""

    variant: Variant
    seed: int
    dir: Path


@dataclass
class SweepSpec:
    """A parsed sweep spec (see the module docstring for the YAML layout)."""

    name: str
    base: str
    overrides: list[str]
    variants: list[Variant]
    seeds: list[int]
    budget_minutes: float | None
    eval: dict[str, Any]
    metrics: list[str]
    labels: dict[str, str] = field(default_factory=dict)
    lower_is_better: list[str] = field(default_factory=list)
    higher_is_better: list[str] = field(default_factory=list)
    slurm: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    raw: DictConfig | None = None
    steps: int | None = None
    reference: str = ""
    confidence: float = 0.95
    stats: str = "t"

    @property
    def reference_variant(self) -> Variant:
        """The variant every other one is compared with (``reference``)."""
        return next(v for v in self.variants if v.name == self.reference)

    def eval_clip_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``synthetic_eval_clips``."""
        return {k: v for k, v in self.eval.items() if k in _EVAL_CLIP_KEYS}

    def eval_call_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``evaluate`` (besides model and clips)."""
        return {k: v for k, v in self.eval.items() if k in _EVAL_CALL_KEYS}


def _as_overrides(value: Any, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple, ListConfig)):
        raise ValueError(f"{where}: overrides must be a list of 'key=value' strings, got {type(value).__name__}")
    out = []
    for o in value:
        if not isinstance(o, str) or "=" not in o:
            raise ValueError(f"{where}: override {o!r} is not a 'key=value' string")
        out.append(o)
    return out


def _check_name(name: str, where: str) -> str:
    name = str(name)
    if not _NAME_RE.match(name):
        raise ValueError(f"{where}: name {name!r} must be folder-safe (letters, digits, _ . + -)")
    return name


def expand(axes: Mapping[str, Any] | None, variants: Sequence[Mapping[str, Any]] | None = None) -> list[Variant]:
    """The grid: product of ``axes`` (axis -> {label: overrides}) in order, then explicit ``variants``."""
    out: list[Variant] = []
    axes = dict(axes or {})
    if axes:
        levels = []
        for axis, choices in axes.items():
            if not isinstance(choices, (Mapping, DictConfig)) or len(choices) == 0:
                raise ValueError(f"axis '{axis}' must map at least one label to its overrides, got {choices!r}")
            levels.append(
                [
                    (_check_name(lab, f"axis '{axis}'"), _as_overrides(ov, f"axis '{axis}', label '{lab}'"))
                    for lab, ov in choices.items()
                ]
            )
        for combo in itertools.product(*levels):
            name = "-".join(lab for lab, _ in combo)
            out.append(Variant(name, " / ".join(lab for lab, _ in combo), tuple(o for _, ovs in combo for o in ovs)))
    for i, v in enumerate(variants or []):
        if not isinstance(v, (Mapping, DictConfig)) or "name" not in v:
            raise ValueError(
                f"variants[{i}] must be a mapping with a 'name' (and 'overrides', optional 'label'), got {v!r}"
            )
        unknown = set(v.keys()) - {"name", "label", "overrides"}
        if unknown:
            raise KeyError(
                f"variants[{i}] ('{v['name']}'): unknown keys {sorted(unknown)}; allowed: label, name, overrides"
            )
        name = _check_name(v["name"], f"variants[{i}]")
        out.append(
            Variant(name, str(v.get("label") or name), tuple(_as_overrides(v.get("overrides"), f"variant '{name}'")))
        )
    if not out:
        raise ValueError("the spec defines no variants: give 'axes' and/or 'variants'")
    names = [v.name for v in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"variant names must be unique, repeated: {dup}")
    return out


def _read_spec(path_or_cfg: str | os.PathLike | Mapping[str, Any] | DictConfig) -> tuple[DictConfig, Path | None]:
    """The spec as a config -> (it, its resolved file; None for a mapping); a bare name finds a shipped spec."""
    if isinstance(path_or_cfg, (Mapping, DictConfig)):
        raw = OmegaConf.create(
            OmegaConf.to_container(path_or_cfg) if isinstance(path_or_cfg, DictConfig) else dict(path_or_cfg)
        )
        path = None
    else:
        path = Path(path_or_cfg)
        if not path.is_file():
            shipped = CONFIG_DIR / "ablations" / (path.name if path.suffix == ".yaml" else f"{path.name}.yaml")
            if not shipped.is_file():
                avail = sorted(p.stem for p in (CONFIG_DIR / "ablations").glob("*.yaml"))
                raise FileNotFoundError(f"sweep spec '{path_or_cfg}' is neither a file nor a shipped spec {avail}")
            path = shipped
        path = path.resolve()
        raw = OmegaConf.load(path)
    if not isinstance(raw, DictConfig):
        raise ValueError("a sweep spec must be a mapping at the top level")
    return raw, path


def _apply_spec_overrides(raw: DictConfig, overrides: Iterable[str]) -> None:
    """Merge ``key=value`` edits into ``raw``, then KeyError for any key a spec does not have, or a missing ``base``."""
    for o in overrides:
        if "=" not in o:
            raise ValueError(f"spec override '{o}' is not of the form key=value")
        k = o.split("=", 1)[0]
        if k.split(".", 1)[0] not in _SPEC_KEYS:
            raise KeyError(f"unknown sweep spec key '{k}' in 'sweep.{o}'; spec keys: {sorted(_SPEC_KEYS)}")
        raw.merge_with_dotlist([o])
    unknown = {str(k) for k in raw.keys()} - _SPEC_KEYS
    if unknown:
        raise KeyError(f"unknown sweep spec keys {sorted(unknown)}; spec keys: {sorted(_SPEC_KEYS)}")
    if "base" not in raw:
        raise KeyError("sweep spec needs 'base' (a config name or path)")


def _sections(container: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``eval`` and ``slurm`` sections -> (eval, slurm); KeyError naming an unknown key."""
    ev = dict(container.get("eval") or {})
    bad = set(ev) - _EVAL_CLIP_KEYS - _EVAL_CALL_KEYS
    if bad:
        raise KeyError(f"unknown eval keys {sorted(bad)}; allowed: {sorted(_EVAL_CLIP_KEYS | _EVAL_CALL_KEYS)}")
    slurm = dict(container.get("slurm") or {})
    bad = set(slurm) - _SLURM_KEYS
    if bad:
        raise KeyError(f"unknown slurm keys {sorted(bad)}; allowed: {sorted(_SLURM_KEYS)}")
    return ev, slurm


def _metrics(container: Mapping[str, Any]) -> list[str]:
    """The table's metrics, each with a known direction (the spec's lists or ``uq4r.eval.directions``)."""
    metrics = list(container.get("metrics") or [])
    if not metrics or not all(isinstance(m, str) for m in metrics):
        raise ValueError(f"'metrics' must be a non-empty list of metric names, got {metrics!r}")
    lower, higher = list(container.get("lower_is_better") or []), list(container.get("higher_is_better") or [])
    both = sorted(set(lower) & set(higher))
    if both:
        raise ValueError(f"metrics {both} are in both 'lower_is_better' and 'higher_is_better'")
    for m in metrics:  # a column without a direction fails here, before anything trains
        metric_higher_is_better(m, lower, higher)
    return metrics


def _seeds(container: Mapping[str, Any]) -> list[int]:
    """The spec's seeds (one integer or a list) -> a non-empty list of distinct integers."""
    seeds = container.get("seeds")
    seeds = [seeds] if isinstance(seeds, int) else list(seeds or [])
    if not seeds or not all(isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"'seeds' must be a non-empty list of distinct integers, got {seeds!r}")
    return [int(s) for s in seeds]


def _steps(container: Mapping[str, Any]) -> int | None:
    """The spec's ``steps``: a positive integer or None."""
    steps = container.get("steps")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(
            f"'steps' must be a positive integer (optimizer steps of every variant) or null, got {steps!r}"
        )
    return steps


def _interval(container: Mapping[str, Any]) -> tuple[float, str]:
    """The paired intervals' ``confidence`` and ``stats`` method, checked."""
    confidence = float(container.get("confidence") or 0.95)
    if not 0.5 <= confidence < 1.0:
        raise ValueError(f"'confidence' must lie in [0.5, 1), got {confidence}")
    stats = str(container.get("stats") or "t")
    if stats not in ("t", "bootstrap"):
        raise ValueError(f"'stats' must be 't' (paired t) or 'bootstrap', got {stats!r}")
    return confidence, stats


def load_spec(
    path_or_cfg: str | os.PathLike | Mapping[str, Any] | DictConfig, overrides: Iterable[str] = ()
) -> SweepSpec:
    """Parse a spec file (or mapping); ``overrides`` are ``key=value`` edits of the spec (without ``sweep.``)."""
    raw, path = _read_spec(path_or_cfg)
    _apply_spec_overrides(raw, overrides)
    container = to_dict(raw)
    ev, slurm = _sections(container)
    metrics = _metrics(container)
    seeds = _seeds(container)
    budget = container.get("budget_minutes")
    base = str(container["base"])
    labels = {str(k): str(v) for k, v in (container.get("labels") or {}).items()}
    # 'labels' names table rows too: an axis label stays folder-safe, its display text need not
    variants = [
        Variant(v.name, labels.get(v.name, v.label), v.overrides)
        for v in expand(container.get("axes"), container.get("variants"))
    ]
    if path is not None and (path.parent / base).is_file():
        base = str((path.parent / base).resolve())
    steps = _steps(container)
    reference = _pick_reference(container.get("reference"), variants)
    confidence, stats = _interval(container)
    return SweepSpec(
        name=_check_name(container.get("name") or (path.stem if path else "sweep"), "spec"),
        base=base,
        overrides=_as_overrides(container.get("overrides"), "spec"),
        variants=variants,
        seeds=seeds,
        budget_minutes=float(budget) if budget else None,
        eval=ev,
        metrics=metrics,
        labels=labels,
        lower_is_better=list(container.get("lower_is_better") or []),
        higher_is_better=list(container.get("higher_is_better") or []),
        slurm=slurm,
        path=path,
        raw=raw,
        steps=steps,
        reference=reference,
        confidence=confidence,
        stats=stats,
    )


def _pick_reference(name: Any, variants: Sequence[Variant]) -> str:
    """The reference variant: the spec's ``reference``, else the one labelled "(ref.)", else the first."""
    if name is not None:
        if str(name) not in {v.name for v in variants}:
            raise KeyError(f"'reference': no variant named {name!r}; variants: {[v.name for v in variants]}")
        return str(name)
    marked = [v.name for v in variants if "(ref.)" in v.label or "(ref)" in v.label]
    return marked[0] if marked else variants[0].name


def metric_higher_is_better(
    name: str, lower_is_better: Sequence[str] = (), higher_is_better: Sequence[str] = ()
) -> bool:
    """Direction of a table column: the spec's own declaration, else the table in ``uq4r.eval.directions``."""
    if name in lower_is_better:
        return False
    if name in higher_is_better:
        return True
    try:
        return declared(name)
    except KeyError as err:
        raise KeyError(
            f"{err.args[0]}; a spec names the direction of any other metric in its "
            "'lower_is_better' or 'higher_is_better' list"
        ) from None


def resolve_run_config(spec: SweepSpec, variant: Variant, seed: int, cli_overrides: Sequence[str] = ()) -> DictConfig:
    """The run's config: base + spec overrides + variant overrides + ``steps`` + CLI overrides + ``seed`` (later wins)."""
    steps = [f"train.max_steps={int(spec.steps)}"] if spec.steps else []
    ovs = [*spec.overrides, *variant.overrides, *steps, *cli_overrides, f"seed={int(seed)}"]
    try:
        return load_config(spec.base, ovs)
    except (KeyError, ValueError, TypeError, FileNotFoundError) as err:
        raise _prefixed(err, f"variant '{variant.name}' (seed {seed})") from err


def _prefixed(err: Exception, where: str) -> Exception:
    # str(KeyError) is the repr of its message: take the message itself so quotes do not pile up
    msg = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    return type(err)(f"{where}: {msg}")


def validate(spec: SweepSpec, cli_overrides: Sequence[str] = ()) -> dict[tuple[str, int], DictConfig]:
    """Resolve every (variant, seed) config and build each variant's model (meta device) and datasets once.

    Returns {(variant name, seed): resolved config}; raises the first KeyError/TypeError/ValueError,
    prefixed with the variant's name, before anything trains.
    """
    # imported only to validate: Lightning (uq4r.lit) adds seconds to `uq4r compare` and `uq4r sweep --collect`
    from uq4r.lit.datamodule import UQ4RDataModule
    from uq4r.lit.module import UQ4RModule

    cfgs: dict[tuple[str, int], DictConfig] = {}
    for v in spec.variants:
        for s in spec.seeds:
            cfgs[(v.name, s)] = resolve_run_config(spec, v, s, cli_overrides)
        cfg = cfgs[(v.name, spec.seeds[0])]
        try:
            for key in ("model", "data", "loss", "train"):
                if key not in cfg:
                    raise KeyError(f"config has no '{key}' section (sections: {list(cfg.keys())})")
            # meta device: the registries check names and kwargs without allocating (paper-scale) weights
            with torch.device("meta"):
                UQ4RModule(cfg)
            UQ4RDataModule(cfg, seed=int(cfg.seed)).setup("fit")
        except (KeyError, ValueError, TypeError) as err:
            raise _prefixed(err, f"variant '{v.name}'") from err
    steps = {name: int(c.train.max_steps) for (name, _), c in cfgs.items()}
    if len(set(steps.values())) > 1:
        raise ValueError(
            f"variants resolve to different train.max_steps {steps}: equal compute needs one step count; "
            "set it for every variant (spec 'steps', --steps, or a spec override) instead of per variant"
        )
    return cfgs
