"""Results: collect the run folders, mean +- std per variant, ``results.md/csv``, ``runs.csv``, the bar chart."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from uq4r.sweep.spec import SweepSpec, metric_higher_is_better
from uq4r.sweep.state import atomic_write, read_json, tail

__all__ = ["collect", "summarize", "write_results"]


def collect(out_dir: str | os.PathLike, spec: SweepSpec | None = None) -> list[dict[str, Any]]:
    """One record per run folder under ``out/runs``: variant, label, seed, status, steps, metrics, error."""
    out_dir = Path(out_dir)
    rows = []
    for job_path in sorted((out_dir / "runs").glob("*/seed_*/run.json")):
        d = job_path.parent
        job = read_json(job_path) or {}
        m = read_json(d / "metrics.json")
        st = read_json(d / "status.json") or {}
        status = "done" if m is not None else st.get("status", "pending")
        err = None
        if status == "failed":
            err = st.get("error") or tail(d / "error.txt", 1)
        rows.append(
            {
                "variant": job.get("variant", d.parent.name),
                "label": job.get("label", d.parent.name),
                "seed": job.get("seed"),
                "dir": str(d),
                "status": status,
                "steps": (m or {}).get("steps"),
                "metrics": (m or {}).get("metrics", {}),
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


def _fmt(mu: float, sd: float, n: int) -> str:
    if n == 0:
        return "–"
    digits = 4 if abs(mu) < 1 else 2
    return f"{mu:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{mu:.{digits}f}"


def summarize(rows: Sequence[Mapping[str, Any]], metrics: Sequence[str]) -> list[dict[str, Any]]:
    """Per variant (first-seen order): label, finished/total runs, steps, {metric: (mean, std, n)}, errors."""
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    out = []
    for name, rs in by.items():
        done = [r for r in rs if r["status"] == "done"]
        out.append(
            {
                "variant": name,
                "label": rs[0]["label"],
                "done": len(done),
                "total": len(rs),
                "seeds": [r["seed"] for r in done],
                "steps": sorted({r["steps"] for r in done if r["steps"] is not None}),
                "stats": {m: _mean_std([r["metrics"].get(m, math.nan) for r in done]) for m in metrics},
                "errors": [f"seed {r['seed']}: {r['error']}" for r in rs if r["status"] == "failed"],
            }
        )
    return out


def write_results(out_dir: str | os.PathLike, spec: SweepSpec, title: str | None = None) -> str:
    """Write results.md / results.csv / runs.csv / results.png from the run folders; returns the markdown."""
    out_dir = Path(out_dir)
    rows = collect(out_dir, spec)
    summ = summarize(rows, spec.metrics)
    hdr = [
        spec.labels.get(m, m)
        + (" ↑" if metric_higher_is_better(m, spec.lower_is_better, spec.higher_is_better) else " ↓")
        for m in spec.metrics
    ]
    best: dict[str, float] = {}
    for m in spec.metrics:
        vals = [s["stats"][m][0] for s in summ if s["stats"][m][2] > 0 and math.isfinite(s["stats"][m][0])]
        if vals:
            best[m] = (
                max(vals) if metric_higher_is_better(m, spec.lower_is_better, spec.higher_is_better) else min(vals)
            )
    lines = [
        f"# {title or spec.name}",
        "",
        f"base `{Path(spec.base).name}`, seeds {spec.seeds}, mean ± std over finished seeds (sample std); best per column in bold.",
        "",
        "| Variant | " + " | ".join(hdr) + " | runs | steps |",
        "|---|" + "---|" * len(hdr) + "---|---|",
    ]
    for s in summ:
        cells = []
        for m in spec.metrics:
            mu, sd, n = s["stats"][m]
            c = _fmt(mu, sd, n)
            cells.append(f"**{c}**" if n and m in best and mu == best[m] and len(summ) > 1 else c)
        steps = "/".join(str(x) for x in s["steps"]) or "–"
        lines.append(f"| {s['label']} | " + " | ".join(cells) + f" | {s['done']}/{s['total']} | {steps} |")
    errs = [(s["label"], e) for s in summ for e in s["errors"]]
    if errs:
        lines += ["", "Failed runs:", ""] + [f"- {lab}, {e}" for lab, e in errs]
    md = "\n".join(lines) + "\n"
    atomic_write(out_dir / "results.md", md)
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["variant", "label", "runs_done", "runs_total"]
            + [f"{m}_{k}" for m in spec.metrics for k in ("mean", "std", "n")]
        )
        for s in summ:
            w.writerow(
                [s["variant"], s["label"], s["done"], s["total"]] + [x for m in spec.metrics for x in s["stats"][m]]
            )
    all_metrics = sorted({k for r in rows for k in r["metrics"]})
    with open(out_dir / "runs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "seed", "status", "steps", "dir", "error"] + all_metrics)
        for r in rows:
            w.writerow(
                [r["variant"], r["seed"], r["status"], r["steps"], r["dir"], r["error"] or ""]
                + [r["metrics"].get(k, "") for k in all_metrics]
            )
    _bar_chart(summ, spec, out_dir / "results.png", title or spec.name)
    return md


def _bar_chart(summ: Sequence[Mapping[str, Any]], spec: SweepSpec, path: Path, title: str) -> None:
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
        ax.set_title(
            spec.labels.get(m, m)
            + (" ↑" if metric_higher_is_better(m, spec.lower_is_better, spec.higher_is_better) else " ↓"),
            fontsize=9,
        )
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
