"""Training throughput: optimizer steps per second of a config with the real losses.

    python benchmarks/train.py [--config quickstart] [--steps 20] [--threads 0] [--json PATH]

Times full steps exactly as `uq4r train` runs them -- data item (generator) + collate,
encode, query of every sampled query, the weighted loss terms, backward, gradient clipping
and an AdamW step -- and reports the data share separately, so "data never bounds CPU
training" can be read off the same run.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402

import _common as C  # noqa: E402


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time ``args.steps`` training steps after ``args.warmup`` -> result dict."""
    from uq4r.config import load_config
    from uq4r.lit.datamodule import collate
    from uq4r.lit.train import prepare

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.override)
    module, dm = prepare(cfg)
    opt = module.configure_optimizers()["optimizer"]
    data_s, step_s = [], []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        batch = collate([dm.train_set[i]])
        t1 = time.perf_counter()
        loss, _ = module.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), float(cfg.train.grad_clip or 1e9))
        opt.step()
        t2 = time.perf_counter()
        if i >= args.warmup:
            data_s.append(t1 - t0)
            step_s.append(t2 - t1)
    total = [d + s for d, s in zip(data_s, step_s)]
    med = sorted(total)[len(total) // 2]
    d = cfg.data.train.datasets
    first = d[next(k for k in d if d[k] is not None)]
    return {
        "config": args.config,
        "overrides": list(args.override),
        "clip": {k: first.get(k) for k in ("num_views", "height", "width", "num_queries")},
        "steps_per_s": 1.0 / med,
        "step_ms": C.summarize([1e3 * x for x in total]),
        "compute_ms": C.summarize([1e3 * x for x in step_s]),
        "data_ms": C.summarize([1e3 * x for x in data_s]),
        "data_share": sum(data_s) / sum(total),
        "machine": C.machine_info(torch.device("cpu")),
    }


def to_markdown(res: dict[str, Any]) -> str:
    """Result dict -> markdown table."""
    rows = [[
        res["config"], str(res["clip"]), f"{res['steps_per_s']:.2f}", res["step_ms"]["median"],
        res["compute_ms"]["median"], res["data_ms"]["median"], f"{100 * res['data_share']:.1f} %",
    ]]
    return "Training throughput (CPU, real losses, batch 1)\n\n" + C.markdown_table(
        ["config", "clip", "steps/s", "step ms (median)", "model+loss+optimizer ms", "data ms", "data share"], rows
    )


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quickstart")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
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
