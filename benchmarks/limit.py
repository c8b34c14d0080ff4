"""Distance to the machine's limit: decoder FLOP/s against measured dense matmul FLOP/s.

The decoder's FLOPs for one ``query`` call (one chunk of Q queries, one (s, t) pair) are
counted by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, attention -- the CPU fused
attention kernel is mapped to torch's own SDPA formula --, convolutions;
element-wise ops, LayerNorm and ``grid_sample`` count zero, so the ratio is the share of
the matmul limit that the counted work reaches). Its time is the median of
``--repeats`` runs. The machine's limit is the best median FLOP/s of square ``torch.mm``
at the same dtype over a few sizes. ``decoder_flops_ratio[Q] = decoder FLOP/s / matmul
FLOP/s``, where the matmul figure (at the best size) is timed interleaved with the
decoder runs, run for run, so that both see the same load on a shared machine
(``ratio_min_times`` uses the least disturbed run of each instead). Unless
``--no-profile``, the ops that dominate the decoder's time at the largest Q are listed
from ``torch.profiler`` (self time, calls, share).

The machine's best limit is the best square matmul over fp32 and bf16 (``best_matmul_dtype``,
``best_matmul_gflops``; bf16 is ~8x fp32 on CPUs with AMX); every ``--precision`` (default
fp32 and bf16, ``uq4r.runtime.precision``'s region) times the decoder against it, and
``decoder_flops_ratio_best[Q]`` is the decoder in its fastest precision over that limit.

    python benchmarks/limit.py [--quick | --smoke] [--q-list 4096,30000] [--dtype fp32]
                               [--precision fp32,bf16] [--json PATH] [--markdown PATH]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _common as C  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count  # noqa: E402

TARGET_RATIO = 0.40


def matmul_gflops(
    device: torch.device, dtype: torch.dtype, sizes: list[int], warmup: int, repeats: int
) -> dict[str, Any]:
    """Dense square matmul throughput -> {best_gflops, per_size: {n: gflops}} (median time per size)."""
    per = {}
    for n in sizes:
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)
        ms = statistics.median(C.time_ms(lambda: torch.mm(a, b), device, warmup, repeats))
        per[n] = 2 * n**3 / (ms * 1e-3) / 1e9
    return {"best_gflops": max(per.values()), "per_size": per}


def _cpu_flash_attention_flop(query, key, value, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of the CPU fused attention kernel from shapes (B, H, Q, d), (B, H, N, d): torch's own SDPA formula."""
    return sdpa_flop_count(query, key, value)


def _fused_linear_flop(x_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of oneDNN's fused linear from shapes, 2 M K N as FlopCounterMode counts addmm.

    Both overloads share one packet: ``default`` (x, weight, bias, attr, ...) and ``binary``
    (x, other, weight, bias, attr); the attr string's position tells them apart.
    """
    w_shape = args[0] if isinstance(args[2], str) else args[1]
    return 2 * math.prod(x_shape[:-1]) * x_shape[-1] * w_shape[0]


# FlopCounterMode knows the CUDA attention kernels but not the CPU one that SDPA dispatches
# to, nor oneDNN's fused linear that the bf16 decoder uses (uq4r.layers.fused), which would
# leave them uncounted on CPU; teach it their formulas.
_CUSTOM_FLOPS = {}
if hasattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu"):
    _CUSTOM_FLOPS[torch.ops.aten._scaled_dot_product_flash_attention_for_cpu] = _cpu_flash_attention_flop
if hasattr(torch.ops.mkldnn, "_linear_pointwise"):
    _CUSTOM_FLOPS[torch.ops.mkldnn._linear_pointwise] = _fused_linear_flop


def count_flops(fn) -> tuple[int, dict[str, int]]:
    """FLOPs of one ``fn()`` call -> (total, per aten op) from FlopCounterMode."""
    with FlopCounterMode(display=False, custom_mapping=_CUSTOM_FLOPS) as fc:
        fn()
    per_op: dict[str, int] = {}
    for ops in fc.get_flop_counts().values():
        for op, n in ops.items():
            name = str(op)
            per_op[name] = max(per_op.get(name, 0), int(n))  # the Global entry holds the totals
    return int(fc.get_total_flops()), per_op


def profile_top(fn, k: int = 12) -> list[dict[str, Any]]:
    """Top-``k`` aten ops of one ``fn()`` call by self time (CPU or CUDA)."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    fn()
    with profile(activities=acts, record_shapes=False) as prof:
        fn()
    cuda = torch.cuda.is_available()
    rows = []
    for e in prof.key_averages():
        self_us = e.self_device_time_total if cuda else e.self_cpu_time_total
        rows.append({"op": e.key, "self_ms": self_us / 1e3, "calls": e.count})
    total = sum(r["self_ms"] for r in rows) or 1.0
    rows.sort(key=lambda r: -r["self_ms"])
    for r in rows:
        r["share"] = r["self_ms"] / total
    return rows[:k]


def _settings(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    gpu = device.type == "cuda"
    if args.smoke:
        s = dict(views=2, size=28, q_list=[256, 1024], mm_sizes=[128, 256], warmup=0, repeats=2)
    elif args.quick:
        s = dict(
            views=8, size=224 if not gpu else 504, q_list=[4096, 30000], mm_sizes=[1024, 2048], warmup=1, repeats=3
        )
    else:
        s = dict(
            views=8,
            size=224 if not gpu else 504,
            q_list=[4096, 30000],
            mm_sizes=[1024, 2048, 3072] if not gpu else [4096, 8192],
            warmup=3,
            repeats=10,
        )
    for key in ("views", "size", "warmup", "repeats"):
        if getattr(args, key) is not None:
            s[key] = getattr(args, key)
    if args.q_list:
        s["q_list"] = [int(x) for x in args.q_list.split(",")]
    if args.mm_sizes:
        s["mm_sizes"] = [int(x) for x in args.mm_sizes.split(",")]
    return s


def _decoder_rows(
    model,
    enc,
    precision: str,
    st: dict[str, Any],
    device: torch.device,
    dtype: torch.dtype,
    ref_mm: dict[str, tuple[torch.dtype, int]],
) -> list[dict[str, Any]]:
    """Decoder FLOP/s per Q in ``precision``, each run interleaved with the matmuls of ``ref_mm`` {label: (dtype, n)}."""
    T = st["views"]
    rows = []
    for Q in st["q_list"]:
        uv, s, t = C.random_queries(Q, T, device)
        uv = uv.to(dtype)

        def fn() -> Any:
            with C.precision_region(precision, device, model):
                return model.query(enc, uv, s, t, chunk_size=Q)  # one chunk: the decoder's own cost

        flops, per_op = count_flops(fn)
        mats = {k: torch.randn(n, n, device=device).to(dt) for k, (dt, n) in ref_mm.items()}
        for _ in range(st["warmup"]):
            fn()
            for a in mats.values():
                torch.mm(a, a)
        dec_ms: list[float] = []
        mm_ms: dict[str, list[float]] = {k: [] for k in mats}
        for _ in range(st["repeats"]):  # interleave decoder and matmul runs so both see the same machine load
            dec_ms.append(C.timed(fn, device)[1])
            for k, a in mats.items():
                mm_ms[k].append(C.timed(lambda: torch.mm(a, a), device)[1])
        ms = statistics.median(dec_ms)
        gf = flops / (ms * 1e-3) / 1e9
        row = {
            "Q": Q,
            "precision": precision,
            "gflop": flops / 1e9,
            "ms": ms,
            "decoder_gflops": gf,
            "flops_per_query": flops / Q,
            "flop_share_per_op": {k: v / flops for k, v in sorted(per_op.items(), key=lambda kv: -kv[1])},
        }
        for k, (_dt, n) in ref_mm.items():
            mm_gf = 2 * n**3 / (statistics.median(mm_ms[k]) * 1e-3) / 1e9
            best = flops / (min(dec_ms) * 1e-3) / 1e9 / (2 * n**3 / (min(mm_ms[k]) * 1e-3) / 1e9)
            row[f"matmul_gflops_{k}"] = mm_gf
            row[f"ratio_{k}"] = gf / mm_gf
            row[f"ratio_min_times_{k}"] = best
        rows.append(row)
    return rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure matmul (fp32 and bf16) and decoder FLOP/s per precision -> result dict."""
    device, dtype, config = C.setup(args)
    st = _settings(args, device)
    precisions = C.precision_list(args.precision, device)
    torch.manual_seed(0)
    model = C.build_model(config, device, dtype, args.override)
    T, S = st["views"], st["size"]
    with torch.inference_mode():
        mm = matmul_gflops(device, dtype, st["mm_sizes"], st["warmup"], st["repeats"])
        n_best = max(mm["per_size"], key=mm["per_size"].get)
        # the machine's limit: the best square matmul over fp32 and bf16 (bf16 on AMX / AVX-512 BF16 CPUs)
        mm_all = {
            "fp32": mm
            if dtype == torch.float32
            else matmul_gflops(device, torch.float32, st["mm_sizes"], st["warmup"], st["repeats"])
        }
        mm_all["bf16"] = matmul_gflops(device, torch.bfloat16, st["mm_sizes"], st["warmup"], st["repeats"])
        best_dtype = max(mm_all, key=lambda k: mm_all[k]["best_gflops"])
        n_limit = max(mm_all[best_dtype]["per_size"], key=mm_all[best_dtype]["per_size"].get)
        ref_mm = {"same": (dtype, n_best), "best": (C.DTYPES[best_dtype], n_limit)}
        by_prec: dict[str, list[dict[str, Any]]] = {}
        encs = {}
        for p in precisions:
            with C.precision_region(p, device, model):
                encs[p] = model.encode(C.random_clip(T, S, S, device, dtype))
            # the run at the script's --dtype in fp32 regions keeps today's figures (decoder vs same-dtype matmul)
            by_prec[p] = _decoder_rows(
                model, encs[p], p, st, device, dtype, ref_mm if p == precisions[0] else {"best": ref_mm["best"]}
            )
        top = None
        if args.profile:
            Q = st["q_list"][-1]
            uv, s, t = C.random_queries(Q, T, device)
            fastest = min(by_prec, key=lambda p: by_prec[p][-1]["ms"])

            def prof() -> Any:
                with C.precision_region(fastest, device, model):
                    return model.query(encs[fastest], uv.to(dtype), s, t, chunk_size=Q)

            top = profile_top(prof)
    rows = [
        dict(r, matmul_gflops=r["matmul_gflops_same"], ratio=r["ratio_same"], ratio_min_times=r["ratio_min_times_same"])
        for r in by_prec[precisions[0]]
    ]
    ratios = {str(r["Q"]): r["ratio"] for r in rows}
    best_matmul = max(
        [mm_all[best_dtype]["best_gflops"]] + [r["matmul_gflops_best"] for rs in by_prec.values() for r in rs]
    )
    best_ratio = {}
    fastest_prec = {}
    for i, Q in enumerate(st["q_list"]):
        p = max(by_prec, key=lambda k: by_prec[k][i]["decoder_gflops"])
        fastest_prec[str(Q)] = p
        best_ratio[str(Q)] = by_prec[p][i]["ratio_best"]
    last = rows[-1]
    lastQ = str(st["q_list"][-1])
    res = {
        "config": config,
        "dtype": args.dtype,
        "precisions": precisions,
        "settings": st,
        "machine": C.machine_info(device),
        "matmul_gflops": max([mm["best_gflops"]] + [r["matmul_gflops"] for r in rows]),
        "matmul_size": n_best,
        "matmul_gflops_per_size": mm["per_size"],
        "matmul_gflops_per_dtype": {k: v["per_size"] for k, v in mm_all.items()},
        "best_matmul_dtype": best_dtype,
        "best_matmul_gflops": best_matmul,
        "best_matmul_size": n_limit,
        "decoder_gflops": {str(r["Q"]): r["decoder_gflops"] for r in rows},
        "decoder_gflops_per_precision": {
            p: {str(r["Q"]): r["decoder_gflops"] for r in rs} for p, rs in by_prec.items()
        },
        "decoder_ms_per_precision": {p: {str(r["Q"]): r["ms"] for r in rs} for p, rs in by_prec.items()},
        "decoder_fastest_precision": fastest_prec,
        "decoder_flops_ratio": ratios,
        "decoder_flops_ratio_best": best_ratio,
        "rows": rows,
        "rows_per_precision": by_prec,
        "profile_top": top,
        "targets": {
            f"decoder_flops_ratio at Q={last['Q']} >= {TARGET_RATIO:g}": last["ratio"] >= TARGET_RATIO,
            f"decoder_flops_ratio_best at Q={lastQ} >= {TARGET_RATIO:g}": best_ratio[lastQ] >= TARGET_RATIO,
        },
    }
    if "fp32" in by_prec and "bf16" in by_prec:
        res["bf16_speedup_decoder"] = {str(a["Q"]): a["ms"] / b["ms"] for a, b in zip(by_prec["fp32"], by_prec["bf16"])}
    return res


def to_markdown(res: dict[str, Any]) -> str:
    """Result dict -> markdown tables (FLOP/s per Q; dominant ops)."""
    st = res["settings"]
    head = (
        C.result_heading("limit.py", res) + f"; T = {st['views']}, {st['size']}x{st['size']}, one chunk per call; "
        f"matmul limit {res['matmul_gflops']:.1f} GFLOP/s (square n = {res['matmul_size']}, best of {st['mm_sizes']})"
    )
    t1 = C.markdown_table(
        [
            "Q",
            "GFLOP (counted)",
            "FLOP/query",
            "decode ms",
            "decoder GFLOP/s",
            "matmul GFLOP/s (interleaved)",
            "ratio",
            "ratio (fastest runs)",
        ],
        [
            [
                r["Q"],
                r["gflop"],
                f"{r['flops_per_query']:,.0f}",
                r["ms"],
                r["decoder_gflops"],
                r["matmul_gflops"],
                f"{100 * r['ratio']:.1f} %",
                f"{100 * r['ratio_min_times']:.1f} %",
            ]
            for r in res["rows"]
        ],
    )
    share = res["rows"][-1]["flop_share_per_op"]
    t2 = C.markdown_table(
        ["aten op", f"share of counted FLOPs (Q={res['rows'][-1]['Q']})"],
        [[k, f"{100 * v:.1f} %"] for k, v in share.items()],
    )
    t3 = C.markdown_table(
        [
            "precision",
            "Q",
            "decode ms",
            "decoder GFLOP/s",
            f"best matmul GFLOP/s ({res['best_matmul_dtype']}, interleaved)",
            "ratio to best",
            "ratio (fastest runs)",
        ],
        [
            [
                p,
                r["Q"],
                r["ms"],
                r["decoder_gflops"],
                r["matmul_gflops_best"],
                f"{100 * r['ratio_best']:.1f} %",
                f"{100 * r['ratio_min_times_best']:.1f} %",
            ]
            for p, rs in res["rows_per_precision"].items()
            for r in rs
        ],
    )
    mmt = C.markdown_table(
        ["matmul dtype", *[f"n = {n}" for n in st["mm_sizes"]]],
        [[k, *[v[n] for n in st["mm_sizes"]]] for k, v in res["matmul_gflops_per_dtype"].items()],
    )
    parts = [
        head,
        t1,
        t2,
        "Square matmul GFLOP/s per dtype\n\n" + mmt,
        "Decoder per precision against the best matmul (`decoder_flops_ratio_best` takes the fastest precision per Q)\n\n"
        + t3,
    ]
    if res["profile_top"]:
        parts.append(
            C.markdown_table(
                ["op (torch.profiler)", "self ms", "calls", "share of self time"],
                [[r["op"], r["self_ms"], r["calls"], f"{100 * r['share']:.1f} %"] for r in res["profile_top"]],
            )
        )
    parts.append("Targets: " + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in res["targets"].items()))
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    C.add_common_args(ap)
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--q-list", dest="q_list", default=None)
    ap.add_argument("--mm-sizes", dest="mm_sizes", default=None)
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--no-profile", dest="profile", action="store_false", help="skip the torch.profiler op table")
    args = ap.parse_args(argv)
    res = run(args)
    return C.emit(res, to_markdown(res), args.json, args.markdown)


if __name__ == "__main__":
    raise SystemExit(main())
