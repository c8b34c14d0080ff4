"""Training throughput: optimizer steps per second of a config with the real losses, fp32 and bf16-mixed in one run.

    python benchmarks/train.py [--config quickstart] [--steps 20] [--precision fp32,bf16-mixed]
                               [--eval-clips 0] [--threads 0] [--json PATH]

Times full steps exactly as `uq4r train` runs them -- data item (generator) + collate,
encode, query of every sampled query, the weighted loss terms, backward, gradient clipping
and an AdamW step with the config's LR schedule -- and reports the data share separately,
so "data never bounds CPU training" can be read off the same run. ``bf16-mixed`` is what
Lightning's ``train.precision=bf16-mixed`` does on a CPU: forward and loss under
``torch.autocast("cpu", bfloat16)``, fp32 weights, gradients and optimizer. Each precision
trains its own model from the same initial weights on the same clips; their steps are
interleaved one by one so both see the same machine load. With ``--eval-clips N`` both
models are evaluated at the end on N held-out clips of the training generator's regime
(``uq4r.eval.protocols.evaluate``, fp32): the metrics at equal steps.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _common as C  # noqa: E402
import torch  # noqa: E402

TRAIN_PRECISIONS = ("fp32", "bf16-mixed")


def _region(precision: str):
    """The autocast region of one training step's forward + loss."""
    if precision == "bf16-mixed":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time ``args.steps`` interleaved training steps per precision after ``args.warmup`` -> result dict."""
    from uq4r.config import load_config
    from uq4r.lit.datamodule import collate
    from uq4r.lit.train import prepare

    precisions = [p.strip() for p in args.precision.split(",") if p.strip()]
    bad = [p for p in precisions if p not in TRAIN_PRECISIONS]
    if bad or not precisions:
        raise KeyError(f"unknown training precision(s) {bad}; choose from {TRAIN_PRECISIONS}")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.override)
    torch.manual_seed(int(cfg.seed))
    module, dm = prepare(cfg)
    runs = {}
    for p in precisions:  # the same initial weights for every precision
        m = copy.deepcopy(module)
        opt_cfg = m.configure_optimizers()
        opt = opt_cfg["optimizer"]
        sched = opt_cfg.get("lr_scheduler", {}).get("scheduler") if isinstance(opt_cfg, dict) else None
        runs[p] = {"module": m, "opt": opt, "sched": sched, "data_s": [], "step_s": [], "loss": []}
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        batch = collate([dm.train_set[i]])
        t1 = time.perf_counter()
        for p, r in runs.items():
            t2 = time.perf_counter()
            with _region(p):
                loss, _ = r["module"].compute_loss(batch)
            r["opt"].zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(r["module"].parameters(), float(cfg.train.grad_clip or 1e9))
            r["opt"].step()
            if r["sched"] is not None:
                r["sched"].step()
            t3 = time.perf_counter()
            r["loss"].append(float(loss.detach()))
            if i >= args.warmup:
                r["data_s"].append(t1 - t0)
                r["step_s"].append(t3 - t2)
    clips = None
    if args.eval_clips:
        from uq4r.apps.quickstart import held_out_regime
        from uq4r.eval.protocols import evaluate, synthetic_eval_clips

        d = cfg.data.train.datasets[next(k for k in cfg.data.train.datasets if cfg.data.train.datasets[k] is not None)]
        clips = synthetic_eval_clips(
            num_clips=args.eval_clips,
            num_views=int(d.num_views),
            height=int(d.height),
            width=int(d.width),
            **held_out_regime(d),
        )
    d = cfg.data.train.datasets
    first = d[next(k for k in d if d[k] is not None)]
    out: dict[str, Any] = {
        "config": args.config,
        "overrides": list(args.override),
        "steps": args.steps,
        "clip": {k: first.get(k) for k in ("num_views", "height", "width", "num_queries")},
        "machine": C.machine_info(torch.device("cpu")),
        "precisions": {},
    }
    for p, r in runs.items():
        total = [a + b for a, b in zip(r["data_s"], r["step_s"])]
        med = sorted(total)[len(total) // 2]
        res = {
            "steps_per_s": 1.0 / med,
            "s_per_step": med,
            "step_ms": C.summarize([1e3 * x for x in total]),
            "compute_ms": C.summarize([1e3 * x for x in r["step_s"]]),
            "data_ms": C.summarize([1e3 * x for x in r["data_s"]]),
            "data_share": sum(r["data_s"]) / sum(total),
            "final_loss_mean_last10": sum(r["loss"][-10:]) / len(r["loss"][-10:]),
        }
        if clips is not None:
            from uq4r.eval.protocols import evaluate

            res["held_out"] = evaluate(r["module"].model.eval(), clips, depth_stride=2)
        out["precisions"][p] = res
    ref = out["precisions"].get("fp32")
    low = out["precisions"].get("bf16-mixed")
    # the fp32 figures keep today's top-level keys, so runs before and after compare
    main = ref or next(iter(out["precisions"].values()))
    out.update({k: main[k] for k in ("steps_per_s", "step_ms", "compute_ms", "data_ms", "data_share")})
    if ref and low:
        out["bf16_speedup_train"] = ref["s_per_step"] / low["s_per_step"]
    return out


def to_markdown(res: dict[str, Any]) -> str:
    """Result dict -> markdown tables (throughput per precision; held-out metrics at equal steps)."""
    rows = [
        [
            res["config"],
            p,
            str(res["clip"]),
            f"{r['steps_per_s']:.2f}",
            r["step_ms"]["median"],
            r["compute_ms"]["median"],
            r["data_ms"]["median"],
            f"{100 * r['data_share']:.1f} %",
            f"{r['final_loss_mean_last10']:.3f}",
        ]
        for p, r in res["precisions"].items()
    ]
    parts = [
        f"Training throughput (CPU, real losses, batch 1, {res['steps']} interleaved steps per precision)\n\n"
        + C.markdown_table(
            [
                "config",
                "precision",
                "clip",
                "steps/s",
                "step ms (median)",
                "model+loss+optimizer ms",
                "data ms",
                "data share",
                "loss (last 10 steps)",
            ],
            rows,
        )
    ]
    if "bf16_speedup_train" in res:
        parts.append(f"bf16-mixed speed-up per step: {res['bf16_speedup_train']:.2f}x")
    evals = {p: r["held_out"] for p, r in res["precisions"].items() if "held_out" in r}
    if evals:
        keys = sorted(set.intersection(*(set(v) for v in evals.values())))
        parts.append(
            "Held-out metrics at equal steps\n\n"
            + C.markdown_table(["metric", *evals], [[k, *[f"{evals[p][k]:.4g}" for p in evals]] for k in keys])
        )
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quickstart")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument(
        "--precision",
        default=",".join(TRAIN_PRECISIONS),
        help=f"comma-separated training precisions, timed interleaved (of {', '.join(TRAIN_PRECISIONS)})",
    )
    ap.add_argument("--eval-clips", type=int, default=0, help="held-out clips to evaluate both models on at the end")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--quick", action="store_true", help="5 timed steps")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--markdown", metavar="PATH")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.warmup = 5, 1
    res = run(args)
    return C.emit(res, to_markdown(res), args.json, args.markdown)


if __name__ == "__main__":
    raise SystemExit(main())
