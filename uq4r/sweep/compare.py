"""``uq4r compare RUN_OR_SWEEP ...``: config, provenance and metric differences of runs, side by side.

Each argument is a run folder (``uq4r train`` / ``quickstart`` / ``eval`` output, or one sweep run
``runs/<variant>/seed_<s>``) or a whole sweep folder (it holds ``runs/``). A sweep folder gives one
column per variant (its finished seeds together; ``--runs``: one column per run). The first column is
the reference: every other column shows its difference from it -- over matched seeds with a paired t
interval when both columns hold the same two or more seeds (``uq4r.sweep.stats``), else the plain
difference. Output: markdown on stdout, and with ``--md`` / ``--csv`` the same as files (the CSV is
long: section, key, one value per column, then the differences).

Where a folder keeps its numbers: ``metrics.json`` (sweep run: ``metrics``; quickstart: ``trained``),
else ``eval.json`` (its ``trained`` row, else its first); its config: ``run.json`` (``config``), else a
sweep ``job.json``, else ``config.yaml``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from uq4r.errors import UserError
from uq4r.eval.directions import higher_is_better
from uq4r.io.provenance import flatten
from uq4r.sweep.stats import PairedDiff, paired_difference

__all__ = ["Column", "load_columns", "compare", "to_markdown", "to_csv", "main"]

_PROVENANCE_ROWS = (
    ("commit", lambda r: ((r.get("git") or {}).get("commit") or "")[:10] or None),
    ("dirty", lambda r: (r.get("git") or {}).get("dirty")),
    ("diff sha256", lambda r: ((r.get("git") or {}).get("diff_sha256") or "")[:12] or None),
    ("uq4r", lambda r: (r.get("versions") or {}).get("uq4r")),
    ("torch", lambda r: (r.get("versions") or {}).get("torch")),
    ("lightning", lambda r: (r.get("versions") or {}).get("lightning")),
    ("numpy", lambda r: (r.get("versions") or {}).get("numpy")),
    ("python", lambda r: (r.get("versions") or {}).get("python")),
    ("cpu", lambda r: (r.get("machine") or {}).get("cpu")),
    ("amx", lambda r: (r.get("machine") or {}).get("amx")),
    ("gpu", lambda r: (r.get("machine") or {}).get("gpu")),
    ("threads", lambda r: (r.get("machine") or {}).get("threads")),
    ("precision", lambda r: r.get("precision")),
    ("config hash", lambda r: (r.get("config_hash") or "")[:12] or None),
)


@dataclass
class Column:
    """One side of the comparison: a run, or a sweep variant (its seeds), with config, provenance and metrics."""

    name: str
    source: str
    config: dict[str, Any]
    provenance: dict[str, Any]
    per_seed: dict[Any, dict[str, float]] = field(default_factory=dict)
    steps: list[int] = field(default_factory=list)

    def mean(self, key: str) -> tuple[float, int]:
        """(mean over seeds, seeds with a finite value) of one metric."""
        vals = [m[key] for m in self.per_seed.values() if key in m and math.isfinite(m[key])]
        return (sum(vals) / len(vals), len(vals)) if vals else (math.nan, 0)


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _numeric(d: Any) -> dict[str, float]:
    if not isinstance(d, Mapping):
        return {}
    return {str(k): float(v) for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def _run_metrics(d: Path) -> tuple[dict[str, float], int | None]:
    """(numeric metrics, final step or None) of a run folder."""
    m = _read(d / "metrics.json")
    if isinstance(m, Mapping):
        if isinstance(m.get("metrics"), Mapping):
            return _numeric(m["metrics"]), m.get("steps")
        if isinstance(m.get("trained"), Mapping):
            return _numeric(m["trained"]), None
        return _numeric(m), m.get("steps") if isinstance(m.get("steps"), int) else None
    e = _read(d / "eval.json")
    if isinstance(e, Mapping) and e:
        row = e.get("trained") if isinstance(e.get("trained"), Mapping) else next(iter(e.values()))
        return _numeric(row), None
    return {}, None


def _run_config(d: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(resolved config as a dict, run.json provenance or {}) of a run folder."""
    rec = _read(d / "run.json")
    prov = rec if isinstance(rec, Mapping) and "git" in rec else {}
    if isinstance(prov.get("config"), Mapping):
        return dict(prov["config"]), dict(prov)
    for job in (_read(d / "job.json"), rec):
        if isinstance(job, Mapping) and isinstance(job.get("config_yaml"), str):
            return dict(OmegaConf.to_container(OmegaConf.create(job["config_yaml"]))), dict(prov)  # type: ignore[arg-type]
    if (d / "config.yaml").is_file():
        return dict(OmegaConf.to_container(OmegaConf.load(d / "config.yaml"))), dict(prov)  # type: ignore[arg-type]
    return {}, dict(prov)


def _seed_of(d: Path, cfg: Mapping[str, Any]) -> Any:
    return cfg.get("seed", d.name)


def _load_run(d: Path, name: str | None = None) -> Column:
    cfg, prov = _run_config(d)
    metrics, steps = _run_metrics(d)
    if not cfg and not metrics and not prov:
        raise UserError(f"uq4r compare: {d} holds no run.json, config.yaml, metrics.json or eval.json")
    return Column(
        name or d.name, str(d), cfg, prov, {_seed_of(d, cfg): metrics} if metrics else {}, [steps] if steps else []
    )


def _short_name(d: Path, paths: Sequence[str | os.PathLike]) -> str:
    """A column name: the folder's name (``variant/seed_s`` for a sweep run), the full path when names repeat."""

    def short(x: Path) -> str:
        return f"{x.parent.name}/{x.name}" if x.name.startswith("seed_") else x.name

    names = [short(Path(q)) for q in paths]
    return short(d) if len(set(names)) == len(names) else str(d)


def load_columns(paths: Sequence[str | os.PathLike], per_run: bool = False) -> list[Column]:
    """The columns of a comparison: one per run folder, one per variant (or run, ``per_run``) of a sweep folder."""
    cols: list[Column] = []
    for p in paths:
        d = Path(p)
        if not d.is_dir():
            raise UserError(f"uq4r compare: {d} is not a folder (give run or sweep folders)")
        run_dirs = sorted(x for x in (d / "runs").glob("*/seed_*") if x.is_dir()) if (d / "runs").is_dir() else []
        if not run_dirs:
            cols.append(_load_run(d, _short_name(d, paths)))
            continue
        by_variant: dict[str, list[Path]] = {}
        for r in run_dirs:
            by_variant.setdefault(r.parent.name, []).append(r)
        for variant, rs in by_variant.items():
            runs = [_load_run(r, f"{variant}/{r.name}") for r in rs]
            if per_run:
                cols.extend(runs)
                continue
            done = [c for c in runs if c.per_seed]
            first = (done or runs)[0]
            cfg = {k: v for k, v in first.config.items() if k != "seed"}
            col = Column(variant, f"{d} ({len(done)}/{len(runs)} runs)", cfg, first.provenance)
            for c in done:
                col.per_seed.update(c.per_seed)
                col.steps.extend(c.steps)
            cols.append(col)
    if len(cols) < 2:
        raise UserError(f"uq4r compare: need at least two runs or variants to compare, got {len(cols)}")
    return cols


def _fmt(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "–"
        return f"{x:.4f}" if abs(x) < 1 else f"{x:.2f}"
    if isinstance(x, (list, dict)):
        return json.dumps(x, separators=(",", ":"))
    return str(x)


def compare(cols: Sequence[Column], level: float = 0.95, metrics: Sequence[str] | None = None) -> dict[str, Any]:
    """{"provenance": rows, "config": rows, "metrics": rows}: each row (key, [value per column], extras)."""
    prov_rows = []
    for key, get in _PROVENANCE_ROWS:
        vals = [get(c.provenance) if c.provenance else None for c in cols]
        if key == "commit" or len({json.dumps(v) for v in vals}) > 1:
            prov_rows.append((key, vals))
    steps = [("/".join(str(s) for s in sorted(set(c.steps))) or None) for c in cols]
    if any(steps):
        prov_rows.append(("steps", steps))
    flat = [flatten(c.config) for c in cols]
    absent = "<absent>"
    keys = sorted(set().union(*[set(f) for f in flat]))
    cfg_rows = [
        (k, [f.get(k, absent) for f in flat])
        for k in keys
        if len({json.dumps(f.get(k, absent), sort_keys=True, default=str) for f in flat}) > 1
    ]
    all_keys = sorted(set().union(*[set(m) for c in cols for m in c.per_seed.values()]))
    if metrics:
        missing = [m for m in metrics if m not in all_keys]
        if missing:
            raise UserError(f"uq4r compare: --metrics {missing} are in no column; reported: {all_keys}")
        all_keys = list(metrics)
    else:  # a per-dataset key equal to its macro key everywhere (one dataset) repeats a row
        seeds = [m for c in cols for m in c.per_seed.values()]
        all_keys = [
            k
            for k in all_keys
            if not (
                "/" in k
                and k.rsplit("/", 1)[-1] in all_keys
                and all(m.get(k) == m.get(k.rsplit("/", 1)[-1]) for m in seeds)
            )
        ]
    met_rows = []
    ref = cols[0]
    for k in all_keys:
        means = [c.mean(k) for c in cols]
        if not any(n for _, n in means):
            continue
        diffs: list[Any] = []
        for c in cols[1:]:
            common = [s for s in c.per_seed if s in ref.per_seed and k in c.per_seed[s] and k in ref.per_seed[s]]
            if len(common) >= 2:
                diffs.append(
                    paired_difference([c.per_seed[s][k] for s in common], [ref.per_seed[s][k] for s in common], level)
                )
            else:
                mu_c, n_c = c.mean(k)
                mu_r, n_r = ref.mean(k)
                diffs.append((mu_c - mu_r) if n_c and n_r else math.nan)
        met_rows.append((k, means, diffs))
    return {"provenance": prov_rows, "config": cfg_rows, "metrics": met_rows, "level": level}


def _diff_text(d: Any) -> str:
    if isinstance(d, PairedDiff):
        digits = 4 if abs(d.mean) < 1 else 2
        text = f"Δ {d.mean:+.{digits}f} [{d.lo:+.{digits}f}, {d.hi:+.{digits}f}] ({d.n} seeds)"
        return f"**{text}**" if d.separated else f"{text} n.s."
    if isinstance(d, float) and math.isfinite(d):
        return f"Δ {d:+.4f}" if abs(d) < 1 else f"Δ {d:+.2f}"
    return "Δ –"


def _arrow(key: str) -> str:
    try:
        return " ↑" if higher_is_better(key) else " ↓"
    except KeyError:
        return ""


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def to_markdown(cols: Sequence[Column], res: Mapping[str, Any]) -> str:
    """The comparison as markdown: columns, provenance, config differences, metrics with differences."""
    names = [_cell(c.name) for c in cols]
    head = "| | " + " | ".join(names) + " |"
    rule = "|---|" + "---|" * len(cols)
    lines = ["# uq4r compare", ""]
    lines += [f"- **{_cell(c.name)}**: {c.source}" + (" (reference)" if i == 0 else "") for i, c in enumerate(cols)]
    lines += ["", "## Provenance", "", head, rule]
    lines += [f"| {k} | " + " | ".join(_cell(_fmt(v)) for v in vals) + " |" for k, vals in res["provenance"]]
    lines += ["", f"## Config differences ({len(res['config'])} keys)", ""]
    if res["config"]:
        lines += [head, rule]
        lines += [f"| `{k}` | " + " | ".join(_cell(_fmt(v)) for v in vals) + " |" for k, vals in res["config"]]
    else:
        lines.append("The resolved configs are identical.")
    pct = f"{100 * res['level']:g} %"
    lines += [
        "",
        "## Metrics",
        "",
        f"Mean over a column's seeds; Δ = column − {names[0]}: over matched seeds with the {pct} paired t "
        f"interval where both hold two or more (**bold**: it excludes 0; n.s.: not separated), else the plain "
        "difference.",
        "",
        "| Metric | " + " | ".join(names) + " |",
        rule,
    ]
    for k, means, diffs in res["metrics"]:
        cells = [_fmt(means[0][0])] + [f"{_fmt(m)}; {_diff_text(d)}" for (m, _), d in zip(means[1:], diffs)]
        lines.append(f"| {_cell(k)}{_arrow(k)} | " + " | ".join(_cell(c) if "**" not in c else c for c in cells) + " |")
    return "\n".join(lines) + "\n"


def to_csv(cols: Sequence[Column], res: Mapping[str, Any]) -> str:
    """The comparison as long CSV: section, key, one value per column, then delta/lo/hi per other column."""
    buf = io.StringIO()
    w = csv.writer(buf)
    others = [c.name for c in cols[1:]]
    w.writerow(
        ["section", "key", *[c.name for c in cols], *[f"{x}_{n}" for n in others for x in ("delta", "lo", "hi")]]
    )
    for k, vals in res["provenance"]:
        w.writerow(["provenance", k, *[_fmt(v) for v in vals]])
    for k, vals in res["config"]:
        w.writerow(["config", k, *[_fmt(v) for v in vals]])
    for k, means, diffs in res["metrics"]:
        extra: list[Any] = []
        for d in diffs:
            if isinstance(d, PairedDiff):
                extra += [d.mean, d.lo, d.hi]
            else:
                extra += [d, "", ""]
        w.writerow(["metric", k, *[m for m, _ in means], *extra])
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``uq4r compare RUN_OR_SWEEP [RUN_OR_SWEEP ...] [--runs] [--metrics K ...] [--md F] [--csv F]``."""
    p = argparse.ArgumentParser(
        prog="uq4r compare",
        description="Config, provenance and metric differences of runs side by side (the first is the reference).",
    )
    p.add_argument("paths", nargs="+", help="run folders and/or sweep folders (a sweep gives one column per variant)")
    p.add_argument("--runs", action="store_true", help="a sweep folder gives one column per run, not per variant")
    p.add_argument("--metrics", nargs="*", default=None, help="only these metric keys (default: every reported one)")
    p.add_argument("--level", type=float, default=0.95, help="confidence level of the paired intervals")
    p.add_argument("--md", default=None, help="also write the markdown to this file")
    p.add_argument("--csv", default=None, help="also write the comparison as CSV to this file")
    a = p.parse_args(argv)
    if not 0.5 <= a.level < 1.0:
        raise UserError(f"uq4r compare: --level must lie in [0.5, 1), got {a.level}")
    cols = load_columns(a.paths, per_run=a.runs)
    res = compare(cols, a.level, a.metrics)
    md = to_markdown(cols, res)
    print(md, end="")
    if a.md:
        Path(a.md).write_text(md)
    if a.csv:
        Path(a.csv).write_text(to_csv(cols, res))
    return 0
