"""Attention paths on CPU in fp32 and bf16 for the decoder's and the backbone's shapes: which one is fastest.

Paths (q, k, v of shape (B, heads, Q or N, width)):

- ``sdpa_fp32``: ``F.scaled_dot_product_attention`` on float32 (today's decoder and backbones);
- ``sdpa_bf16``: the same on bfloat16 inputs (what a bf16-cast model runs);
- ``sdpa_autocast``: float32 inputs under ``torch.autocast("cpu", bfloat16)`` (casts included);
- ``explicit_bf16``: bf16 ``q @ k^T``, float32 softmax, bf16 ``@ v`` (AMX matmuls, no fused kernel).

Decoder shapes: one tile of queries grouped by target view, ``groups x heads`` batches of
``queries`` each against ``keys`` target tokens (64 ... 1000), head width 16 or 32. Backbone
shapes: frame attention (views x heads, 256 tokens of a 224 x 224 view, width 64) and global
attention over 4 views (1024 tokens). Runs are interleaved path by path; the figure is the
median; ``max_abs_diff`` is against ``sdpa_fp32``.

    python benchmarks/attention.py [--quick | --smoke] [--threads N] [--json PATH] [--markdown PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from collections.abc import Callable
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _common as C  # noqa: E402
import torch  # noqa: E402
from torch.nn import functional as F  # noqa: E402

PATHS = ("sdpa_fp32", "sdpa_bf16", "sdpa_autocast", "explicit_bf16")


def _explicit(q, k, v):
    """Matmul - softmax (float32) - matmul attention."""
    a = (q @ k.transpose(-1, -2)).float() * (q.shape[-1] ** -0.5)
    return a.softmax(-1).to(v.dtype) @ v


def _paths(q, k, v) -> dict[str, Callable[[], torch.Tensor]]:
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()

    def autocast():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return F.scaled_dot_product_attention(q, k, v)

    return {
        "sdpa_fp32": lambda: F.scaled_dot_product_attention(q, k, v),
        "sdpa_bf16": lambda: F.scaled_dot_product_attention(qb, kb, vb),
        "sdpa_autocast": autocast,
        "explicit_bf16": lambda: _explicit(qb, kb, vb),
    }


def shapes(mode: str) -> list[dict[str, Any]]:
    """The (name, B, heads, Q, N, width) cases of a sweep ``mode`` ('full' | 'quick' | 'smoke')."""
    if mode == "smoke":
        return [
            dict(role="decoder", B=2, heads=2, Q=64, N=64, d=16),
            dict(role="backbone", B=1, heads=2, Q=64, N=64, d=32),
        ]
    keys = [64, 256, 775, 1000] if mode == "full" else [256, 775]
    out = [dict(role="decoder", B=8, heads=h, Q=256, N=n, d=d) for d, h in ((16, 4), (32, 8)) for n in keys]
    out += [
        dict(role="backbone frame", B=4, heads=6, Q=256, N=256, d=64),
        dict(role="backbone global", B=1, heads=6, Q=1024, N=1024, d=64),
    ]
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time every path on every shape -> result dict."""
    if args.threads:
        torch.set_num_threads(args.threads)
    mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    warmup, repeats = (1, 3) if mode == "smoke" else (3, 7 if mode == "quick" else 15)
    device = torch.device("cpu")
    rows = []
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for sh in shapes(mode):
            q = torch.randn(sh["B"], sh["heads"], sh["Q"], sh["d"], generator=g)
            k = torch.randn(sh["B"], sh["heads"], sh["N"], sh["d"], generator=g)
            v = torch.randn(sh["B"], sh["heads"], sh["N"], sh["d"], generator=g)
            fns = _paths(q, k, v)
            ref = fns["sdpa_fp32"]()
            for _ in range(warmup):
                for fn in fns.values():
                    fn()
            ms: dict[str, list[float]] = {p: [] for p in fns}
            for _ in range(repeats):
                for p, fn in fns.items():
                    ms[p].append(C.timed(fn, device)[1])
            med = {p: statistics.median(v) for p, v in ms.items()}
            diff = {p: float((fns[p]().float() - ref).abs().max()) for p in fns}
            fastest = min(med, key=med.get)
            rows.append(
                {
                    **sh,
                    "ms": med,
                    "max_abs_diff": diff,
                    "fastest": fastest,
                    "speedup_vs_fp32": {p: med["sdpa_fp32"] / m for p, m in med.items()},
                }
            )
    return {
        "mode": mode,
        "machine": C.machine_info(device),
        "rows": rows,
        "fastest_per_shape": {
            f"{r['role']} B{r['B']} h{r['heads']} Q{r['Q']} N{r['N']} d{r['d']}": r["fastest"] for r in rows
        },
    }


def to_markdown(res: dict[str, Any]) -> str:
    """Result dict -> one markdown table (ms per path, speed-up of the fastest, its max difference)."""
    m = res["machine"]
    head = (
        f"### attention.py on {m['cpu']} ({m['torch_threads']} torch threads, torch {m['torch']}; "
        f"load avg {m['load_average_1_5_15']})"
    )
    rows = [
        [
            r["role"],
            f"{r['B']}x{r['heads']}",
            r["Q"],
            r["N"],
            r["d"],
            *[r["ms"][p] for p in PATHS],
            r["fastest"],
            f"{r['speedup_vs_fp32'][r['fastest']]:.2f}x",
            f"{r['max_abs_diff'][r['fastest']]:.2g}",
        ]
        for r in res["rows"]
    ]
    return (
        head
        + "\n\n"
        + C.markdown_table(
            [
                "shape",
                "batch x heads",
                "queries",
                "keys",
                "width",
                *[f"{p} ms" for p in PATHS],
                "fastest",
                "vs sdpa_fp32",
                "max diff",
            ],
            rows,
        )
    )


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true")
    mode.add_argument("--smoke", action="store_true")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--markdown", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args)
    return C.emit(res, to_markdown(res), args.json, args.markdown)


if __name__ == "__main__":
    raise SystemExit(main())
