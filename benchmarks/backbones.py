"""CPU forward time of our ``da3_vit`` against the reference DA3 encoder, same config and weights.

Reference: PyPI ``depth-anything-3==0.1.1`` (install with ``pip install --no-deps
depth-anything-3==0.1.1 addict einops``; benchmark-only, never a runtime dependency). Without
it the benchmark times our encoder alone (fp32 and bf16) and says why the reference is missing.

Config: DA3-Small (width 384, 12 blocks, 6 heads, MLP FFN, alternation from block 4,
outputs [5, 7, 9, 11]), one clip of 4 views at 224 x 224, float32, eval, no grad. Both
models see the same already-normalized images and the same weights (ours are loaded from
the reference's state dict, so the run also checks that the outputs agree). Runs are
interleaved (ours, reference, reference, ours, ...) after a warm-up; the figure is the
median of 5 runs each (the minimum is printed too: on a shared machine it is
the figure least disturbed by other processes).

Our encoder also runs in bf16 (``torch.autocast``) in the same interleaved loop; the JSON
key ``ratio_bf16_vs_reference_fp32`` is ours in bf16 over the reference in fp32 (null without
the reference).

    python benchmarks/backbones.py [--quick] [--json PATH] [--threads N] [--reps N] [--clock wall|cpu]
                                   [--precision fp32,bf16]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
import warnings

import torch

from uq4r.backbones.da3 import da3_small


def _reference_small():
    """The reference DA3-Small encoder (DinoVisionTransformer) or None with the reason."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from depth_anything_3.model.dinov2.vision_transformer import vit_small
    except ImportError as err:
        return None, (
            f"reference package not importable ({err}); install it for the benchmark only with "
            "`pip install --no-deps depth-anything-3==0.1.1 addict einops`"
        )
    # DA3 prints at info level inside forward; keep the timing loop quiet (WARN = 1).
    from depth_anything_3.utils.logger import logger as da3_logger

    da3_logger.level = 1
    ref = vit_small(
        patch_size=14, img_size=518, ffn_layer="mlp", alt_start=4, qknorm_start=4, rope_start=4, cat_token=True
    )
    return ref, ""


def _time(fn, reps: int, clock=time.perf_counter) -> list[float]:
    out = []
    for _ in range(reps):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the process exit code."""
    import os

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import _common as C

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced run: 2 views at 112 x 112, median of 3")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON to PATH")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    ap.add_argument("--reps", type=int, default=0, help="timed runs per model (default 5, --quick 3)")
    ap.add_argument(
        "--precision",
        default="fp32,bf16",
        help="precisions of our encoder timed in the same run (bf16: torch.autocast; the reference runs fp32)",
    )
    ap.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall: elapsed time (default); cpu: process CPU time, steadier on a shared machine "
        "(use with --threads 1, since idle-spinning threads count as CPU time)",
    )
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    precisions = C.precision_list(args.precision, device)

    ref, why = _reference_small()
    if ref is None:
        print(f"reference missing: {why}; timing our encoder only")

    views, size, reps = (2, 112, 3) if args.quick else (4, 224, 5)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    reps = args.reps or reps
    torch.manual_seed(0)
    ours = da3_small()
    if ref is not None:
        with torch.no_grad():
            # Move every parameter off its init so the agreement check means something.
            for p in ref.parameters():
                p.add_(0.02 * torch.randn_like(p))
        ref.eval()
        ours.load_state_dict(ours.checkpoint_filter_fn(ref.state_dict()), strict=True)
    ours.eval()
    x = torch.randn(1, views, 3, size, size)

    def run_ours(p: str):
        def fn():
            with C.precision_region(p, device):
                return ours.forward_tokens(x, "first")

        return fn

    def run_ref():
        return ref.get_intermediate_layers(x, ours.out_layers, ref_view_strategy="first")[0]

    runs = {f"ours_{p}": run_ours(p) for p in precisions}
    if ref is not None:
        runs["reference_fp32"] = run_ref
    times: dict[str, list[float]] = {k: [] for k in runs}
    max_diff = None
    with torch.inference_mode():
        base = run_ours("fp32")()
        diffs = {}
        for p in precisions:
            o = run_ours(p)()
            diffs[p] = max((fa.float() - fb).abs().max().item() for fa, fb in zip(o.feats, base.feats))
        if ref is not None:
            b = run_ref()
            max_diff = max(
                max((fa - fb).abs().max().item() for fa, (fb, _) in zip(base.feats, b)),
                max((ca - cb).abs().max().item() for ca, (_, cb) in zip(base.cameras, b)),
            )
        for fn in runs.values():  # warm-up
            fn()
        for r in range(reps):
            # Rotate who goes first so drift (thermal, caches) hits every run equally.
            order = list(runs)
            order = order[r % len(order) :] + order[: r % len(order)]
            for k in order:
                times[k].extend(_time(runs[k], 1, clock))

    med = {k: statistics.median(v) for k, v in times.items()}
    res = {
        "benchmark": "da3_vit forward, CPU",
        "config": {
            "variant": "da3_small",
            "embed_dim": 384,
            "depth": 12,
            "batch": 1,
            "views": views,
            "height": size,
            "width": size,
            "dtype": "float32",
            "precisions": precisions,
            "reps": reps,
            "quick": args.quick,
            "clock": args.clock,
        },
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "times_s": times,
        "median_s": med,
        "max_abs_diff_vs_fp32": diffs,
        "reference": "depth-anything-3 0.1.1 DinoVisionTransformer.get_intermediate_layers"
        if ref is not None
        else None,
        "reference_missing": why or None,
        "ratio_bf16_vs_reference_fp32": None,
    }
    if "ours_bf16" in med and "ours_fp32" in med:
        res["bf16_speedup"] = med["ours_fp32"] / med["ours_bf16"]
    if ref is not None:
        t_ours, t_ref = times["ours_fp32"], times["reference_fp32"]
        res.update(
            {
                "ours_s": t_ours,
                "reference_s": t_ref,
                "ours_median_s": med["ours_fp32"],
                "reference_median_s": med["reference_fp32"],
                "ratio_ours_over_reference": med["ours_fp32"] / med["reference_fp32"],
                "ratio_ours_over_reference_min": min(t_ours) / min(t_ref),  # least disturbed by other processes
                "max_abs_diff": max_diff,
            }
        )
        if "ours_bf16" in med:
            res["ratio_bf16_vs_reference_fp32"] = med["ours_bf16"] / med["reference_fp32"]
    print(
        f"DA3-Small encoder, 1 x {views} views at {size} x {size}, {torch.get_num_threads()} threads, "
        f"median of {reps} interleaved runs, {args.clock} clock"
    )
    print()
    print("| model | median forward (ms) | min forward (ms) | ratio to our fp32 (median) | max diff vs our fp32 |")
    print("|---|---:|---:|---:|---:|")
    for k, v in times.items():
        d = diffs.get(k[len("ours_") :]) if k.startswith("ours_") else max_diff
        print(
            f"| {k} | {med[k] * 1e3:.1f} | {min(v) * 1e3:.1f} | {med[k] / med['ours_fp32']:.3f} | "
            f"{'n/a' if d is None else f'{d:.2e}'} |"
        )
    print()
    if res["ratio_bf16_vs_reference_fp32"] is not None:
        print(f"ours bf16 / reference fp32: {res['ratio_bf16_vs_reference_fp32']:.3f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
