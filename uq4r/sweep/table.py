"""Results: collect the run folders, mean +- std and paired differences, ``results.md/csv``, ``runs.csv``, the chart."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from uq4r.sweep.spec import SweepSpec, metric_higher_is_better
from uq4r.sweep.state import atomic_write, read_job, read_json, tail
from uq4r.sweep.stats import PairedDiff, paired_difference, seeds_to_separate, t_quantile_source

__all__ = ["collect", "summarize", "write_results", "metric_keys"]


def collect(out_dir: str | os.PathLike, spec: SweepSpec | None = None) -> list[dict[str, Any]]:
    """One record per run folder under ``out/runs``: variant, label, seed, status, steps, seconds, metrics, error."""
    out_dir = Path(out_dir)
    rows = []
    for d in sorted(p for p in (out_dir / "runs").glob("*/seed_*") if p.is_dir()):
        job = read_job(d)
        if job is None:
            continue
        m = read_json(d / "metrics.json")
        st = read_json(d / "status.json") or {}
        status = st.get("status", "pending")
        if m is not None:  # runs from before the `truncated` flag: a final step short of max_steps is one
            short = m.get("steps") is not None and m.get("max_steps") is not None and m["steps"] < m["max_steps"]
            status = "truncated" if m.get("truncated", short) else "done"
        err = None
        if status == "failed":
            err = st.get("error") or tail(d / "error.txt", 1)
        metrics = {
            k: float(v)
            for k, v in ((m or {}).get("metrics") or {}).items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
        }
        rows.append(
            {
                "variant": job.get("variant", d.parent.name),
                "label": job.get("label", d.parent.name),
                "seed": job.get("seed"),
                "dir": str(d),
                "status": status,
                "steps": (m or {}).get("steps"),
                "max_steps": (m or {}).get("max_steps"),
                "train_seconds": (m or {}).get("train_seconds_this_session"),
                "seconds_per_step": (m or {}).get("seconds_per_step"),
                "cap_minutes": job.get("budget_minutes"),
                "commit": (m or {}).get("commit"),
                "config_hash": (m or {}).get("config_hash") or job.get("config_hash"),
                "metrics": metrics,
                "error": err,
            }
        )
    if spec is not None:  # rows in spec order; folders of variants no longer in the spec are left out
        order = {v.name: i for i, v in enumerate(spec.variants)}
        labels = {v.name: v.label for v in spec.variants}
        seeds = set(spec.seeds)
        rows = [dict(r, label=labels[r["variant"]]) for r in rows if r["variant"] in order and r["seed"] in seeds]
        rows.sort(key=lambda r: (order[r["variant"]], spec.seeds.index(r["seed"])))
    return rows


def _mean_std(vals: Sequence[float]) -> tuple[float, float, int]:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return math.nan, math.nan, 0
    mu = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - mu) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return mu, sd, len(vals)


def _digits(x: float) -> int:
    return 4 if abs(x) < 1 else 2


def _fmt(mu: float, sd: float, n: int) -> str:
    if n == 0:
        return "–"
    digits = _digits(mu)
    return f"{mu:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{mu:.{digits}f}"


def metric_keys(rows: Sequence[Mapping[str, Any]], first: Sequence[str] = ()) -> list[str]:
    """Every numeric metric key the runs report: ``first`` (the spec's columns) in order, then the rest sorted."""
    seen = {k for r in rows for k in r["metrics"]}
    return [*[m for m in first], *sorted(seen - set(first))]


def _direction(m: str, spec: SweepSpec | None) -> bool | None:
    try:
        return metric_higher_is_better(m, *(() if spec is None else (spec.lower_is_better, spec.higher_is_better)))
    except KeyError:
        return None  # a metric (e.g. a plugin's) with no declared direction: shown, with no arrow


def _arrow(m: str, spec: SweepSpec | None) -> str:
    d = _direction(m, spec)
    return "" if d is None else (" ↑" if d else " ↓")


def summarize(
    rows: Sequence[Mapping[str, Any]],
    metrics: Sequence[str],
    reference: str | None = None,
    level: float = 0.95,
    method: str = "t",
) -> list[dict[str, Any]]:
    """Per variant (first-seen order): label, runs, steps, seconds, {metric: (mean, std, n)}, paired diffs, errors.

    Only runs that finished their ``max_steps`` count (``truncated`` runs are listed, not averaged), so
    every mean and every difference compares equal training. ``diffs[m]`` is the
    :class:`~uq4r.sweep.stats.PairedDiff` of the variant against ``reference`` over their common seeds.
    """
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    ref_rows = {r["seed"]: r for r in by.get(reference or "", []) if r["status"] == "done"}
    out = []
    for name, rs in by.items():
        done = [r for r in rs if r["status"] == "done"]
        secs = [float(r["train_seconds"]) for r in done if r.get("train_seconds") is not None]
        sps = [float(r["seconds_per_step"]) for r in done if r.get("seconds_per_step") is not None]
        diffs = {}
        if reference is not None and name != reference:
            common = [r for r in done if r["seed"] in ref_rows]
            for m in metrics:
                diffs[m] = paired_difference(
                    [r["metrics"].get(m, math.nan) for r in common],
                    [ref_rows[r["seed"]]["metrics"].get(m, math.nan) for r in common],
                    level,
                    method,
                )
        out.append(
            {
                "variant": name,
                "label": rs[0]["label"],
                "done": len(done),
                "total": len(rs),
                "seeds": [r["seed"] for r in done],
                "steps": sorted({r["steps"] for r in done if r["steps"] is not None}),
                "truncated": [(r["seed"], r["steps"], r.get("max_steps")) for r in rs if r["status"] == "truncated"],
                "train_seconds": sum(secs) / len(secs) if secs else math.nan,
                "seconds_per_step": sum(sps) / len(sps) if sps else math.nan,
                "commits": sorted({str(r["commit"])[:10] for r in done if r.get("commit")}),
                "stats": {m: _mean_std([r["metrics"].get(m, math.nan) for r in done]) for m in metrics},
                "diffs": diffs,
                "errors": [f"seed {r['seed']}: {r['error']}" for r in rs if r["status"] == "failed"],
            }
        )
    return out


def _fmt_diff(d: PairedDiff | None) -> str:
    if d is None or d.n == 0:
        return "Δ –"
    digits = _digits(d.mean)
    if d.n < 2:
        return f"Δ {d.mean:+.{digits}f} (1 seed, no interval)"
    text = f"Δ {d.mean:+.{digits}f} [{d.lo:+.{digits}f}, {d.hi:+.{digits}f}]"
    return f"**{text}**" if d.separated else f"{text} n.s."


def _method_text(spec: SweepSpec) -> str:
    pct = f"{100 * spec.confidence:g} %"
    if spec.stats == "bootstrap":
        return f"{pct} percentile bootstrap interval of the mean paired difference (10 000 resamples)"
    return f"{pct} paired t interval (t quantile: {t_quantile_source()})"


def _steps_text(s: Mapping[str, Any]) -> str:
    steps = "/".join(str(x) for x in s["steps"]) or "–"
    if s["truncated"]:
        steps += " (" + ", ".join(f"seed {seed} truncated at {st}" for seed, st, _ in s["truncated"]) + ")"
    return steps


def _seconds_text(s: Mapping[str, Any]) -> str:
    if not math.isfinite(s["train_seconds"]):
        return "–"
    sps = f" ({s['seconds_per_step']:.2f} s/step)" if math.isfinite(s["seconds_per_step"]) else ""
    return f"{s['train_seconds']:.0f}{sps}"


def _needed_line(summ: Sequence[Mapping[str, Any]], metrics: Sequence[str], spec: SweepSpec) -> str:
    parts = []
    for s in summ:
        if not s["diffs"]:
            continue
        cells = []
        for m in metrics:
            d = s["diffs"].get(m)
            if d is None or d.n < 2:
                continue
            need = seeds_to_separate(d.mean, d.sd, spec.confidence)
            if d.separated:
                tag = f"{need} (separated at {d.n})" if need is not None else "separated"
            elif d.mean == 0 or not math.isfinite(d.mean):
                tag = "none (no difference)"
            else:
                tag = "> 1000" if need is None else str(need)
            cells.append(f"{spec.labels.get(m, m)} {tag}")
        if cells:
            parts.append(f"{s['label']}: " + ", ".join(cells))
    if not parts:
        return ""
    return (
        f"Seeds needed to separate the observed differences at {100 * spec.confidence:g} % (paired t, taking the "
        "observed mean and sd of the differences as true): " + "; ".join(parts) + "."
    )


def _shown_extra(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> list[str]:
    """Keys worth a markdown row: some finite value, and not a per-dataset copy of the macro key (one dataset)."""
    out = []
    for k in keys:
        vals = [r["metrics"].get(k, math.nan) for r in rows]
        if not any(math.isfinite(v) for v in vals):
            continue
        macro = k.rsplit("/", 1)[-1]
        if macro != k and macro in keys and all(r["metrics"].get(macro) == r["metrics"].get(k) for r in rows):
            continue
        out.append(k)
    return out


def _header_lines(
    spec: SweepSpec,
    summ: Sequence[Mapping[str, Any]],
    rows: Sequence[Mapping[str, Any]],
    ref_label: str,
    title: str | None,
) -> list[str]:
    """Title, the equal-compute line and how to read the cells."""
    steps_all = sorted({x for s in summ for x in s["steps"]})
    caps = sorted({float(r["cap_minutes"]) for r in rows if r.get("cap_minutes")})
    return [
        f"# {title or spec.name}",
        "",
        f"base `{Path(spec.base).name}`, seeds {spec.seeds}; equal compute: "
        f"{'/'.join(str(x) for x in steps_all) or '–'} optimizer steps per run"
        + (f" (wall-clock cap {'/'.join(f'{c:g}' for c in caps)} min per run)" if caps else "")
        + ".",
        "",
        f"Cells: mean ± sample std over the seeds that finished their steps; Δ = variant − reference "
        f"({ref_label}) over matched seeds, {_method_text(spec)}. **Bold**: the interval excludes 0; "
        f"n.s.: not separated at {100 * spec.confidence:g} %. ↑/↓: higher/lower is better.",
        "",
    ]


def _main_table(spec: SweepSpec, summ: Sequence[Mapping[str, Any]], ref: str) -> list[str]:
    """The table of the spec's metrics: one row per variant, Δ against the reference in each cell."""
    hdr = [spec.labels.get(m, m) + _arrow(m, spec) for m in spec.metrics]
    lines = [
        "| Variant | " + " | ".join(hdr) + " | runs | steps | train s/run |",
        "|---|" + "---|" * len(hdr) + "---|---|---|",
    ]
    for s in summ:
        cells = []
        for m in spec.metrics:
            c = _fmt(*s["stats"][m])
            if s["variant"] == ref:
                c += " (ref.)" if s["stats"][m][2] else ""
            elif s["stats"][m][2]:
                c += "; " + _fmt_diff(s["diffs"].get(m))
            cells.append(c)
        lines.append(
            f"| {s['label']} | "
            + " | ".join(cells)
            + f" | {s['done']}/{s['total']} | {_steps_text(s)} | {_seconds_text(s)} |"
        )
    return lines


def _other_metrics_table(
    spec: SweepSpec,
    summ: Sequence[Mapping[str, Any]],
    rows: Sequence[Mapping[str, Any]],
    all_metrics: Sequence[str],
    ref: str,
    ref_label: str,
) -> list[str]:
    """The table of every other metric the runs report, metrics as rows (empty with one variant or none)."""
    extra = [m for m in _shown_extra(rows, all_metrics) if m not in spec.metrics]
    if not extra or len(summ) <= 1:
        return []
    others = [s for s in summ if s["variant"] != ref]
    ref_s = next((s for s in summ if s["variant"] == ref), None)
    lines = [
        "",
        "All other metrics the runs report (Δ vs the reference as above):",
        "",
        "| Metric | " + (f"{ref_label} | " if ref_s else "") + " | ".join(s["label"] for s in others) + " |",
        "|---|" + ("---|" if ref_s else "") + "---|" * len(others),
    ]
    for m in extra:
        cells = ([_fmt(*ref_s["stats"][m])] if ref_s else []) + [
            _fmt(*s["stats"][m]) + ("; " + _fmt_diff(s["diffs"].get(m)) if s["stats"][m][2] else "") for s in others
        ]
        lines.append(f"| {m.replace('|', chr(92) + '|')}{_arrow(m, spec)} | " + " | ".join(cells) + " |")
    return lines


def _results_markdown(
    spec: SweepSpec,
    summ: Sequence[Mapping[str, Any]],
    rows: Sequence[Mapping[str, Any]],
    all_metrics: Sequence[str],
    title: str | None,
) -> str:
    """results.md: the header, the main table, seeds needed, commits, the other metrics and the failed runs."""
    ref = spec.reference or spec.variants[0].name
    ref_label = next((s["label"] for s in summ if s["variant"] == ref), ref)
    lines = _header_lines(spec, summ, rows, ref_label, title) + _main_table(spec, summ, ref)
    needed = _needed_line(summ, spec.metrics, spec)
    if needed:
        lines += ["", needed]
    commits = sorted({c for s in summ for c in s["commits"]})
    if commits:
        lines += [
            "",
            f"Code: commit{'s' if len(commits) > 1 else ''} {', '.join(commits)} (run.json in each run folder).",
        ]
    lines += _other_metrics_table(spec, summ, rows, all_metrics, ref, ref_label)
    errs = [(s["label"], e) for s in summ for e in s["errors"]]
    if errs:
        lines += ["", "Failed runs:", ""] + [f"- {lab}, {e}" for lab, e in errs]
    return "\n".join(lines) + "\n"


def _write_results_csv(path: Path, summ: Sequence[Mapping[str, Any]], all_metrics: Sequence[str]) -> None:
    """results.csv: one row per variant, mean / std / n and the paired difference of every metric."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        keys = ("mean", "std", "n", "delta", "delta_lo", "delta_hi", "delta_n", "separated")
        w.writerow(
            ["variant", "label", "runs_done", "runs_total", "steps", "train_seconds"]
            + [f"{m}_{k}" for m in all_metrics for k in keys]
        )
        for s in summ:
            vals: list[Any] = []
            for m in all_metrics:
                d = s["diffs"].get(m)
                vals += [*s["stats"][m]] + (
                    [d.mean, d.lo, d.hi, d.n, int(d.separated)] if d is not None else ["", "", "", "", ""]
                )
            w.writerow(
                [s["variant"], s["label"], s["done"], s["total"], "/".join(map(str, s["steps"])), s["train_seconds"]]
                + vals
            )


def _write_runs_csv(path: Path, rows: Sequence[Mapping[str, Any]], all_metrics: Sequence[str]) -> None:
    """runs.csv: one row per run (status, steps, time, commit, folder, error and every metric)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "variant",
                "seed",
                "status",
                "steps",
                "max_steps",
                "train_seconds",
                "commit",
                "config_hash",
                "dir",
                "error",
            ]
            + list(all_metrics)
        )
        for r in rows:
            w.writerow(
                [
                    r["variant"],
                    r["seed"],
                    r["status"],
                    r["steps"],
                    r["max_steps"],
                    r["train_seconds"],
                    r["commit"] or "",
                ]
                + [r["config_hash"] or "", r["dir"], r["error"] or ""]
                + [r["metrics"].get(k, "") for k in all_metrics]
            )


def write_results(out_dir: str | os.PathLike, spec: SweepSpec, title: str | None = None) -> str:
    """Write results.md / results.csv / runs.csv / results.png from the run folders; returns the markdown."""
    out_dir = Path(out_dir)
    rows = collect(out_dir, spec)
    all_metrics = metric_keys(rows, spec.metrics)
    ref = spec.reference or spec.variants[0].name
    summ = summarize(rows, all_metrics, ref, spec.confidence, spec.stats)
    md = _results_markdown(spec, summ, rows, all_metrics, title)
    atomic_write(out_dir / "results.md", md)
    _write_results_csv(out_dir / "results.csv", summ, all_metrics)
    _write_runs_csv(out_dir / "runs.csv", rows, all_metrics)
    _bar_chart(summ, spec, out_dir / "results.png", title or spec.name)
    return md


def _bar_chart(summ: Sequence[Mapping[str, Any]], spec: SweepSpec, path: Path, title: str) -> None:
    # imported on first use: matplotlib adds seconds to every `uq4r sweep` / `uq4r compare` start
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(spec.metrics)
    fig, axes = plt.subplots(1, n, figsize=(max(3.2, 1.1 * len(summ) + 1.5) * n, 3.6), squeeze=False)
    labels = [s["label"] for s in summ]
    for ax, m in zip(axes[0], spec.metrics):
        mus = [s["stats"][m][0] if s["stats"][m][2] else 0.0 for s in summ]
        sds = [s["stats"][m][1] if s["stats"][m][2] else 0.0 for s in summ]
        ax.bar(range(len(summ)), mus, yerr=sds, capsize=4, color=[f"C{i}" for i in range(len(summ))])
        ax.set_xticks(range(len(summ)), labels, rotation=25, ha="right", fontsize=8)
        ax.set_title(spec.labels.get(m, m) + _arrow(m, spec), fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
