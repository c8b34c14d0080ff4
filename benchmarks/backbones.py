"""CPU forward time of our ``da3_vit`` against the reference DA3 encoder, same config and weights.

Reference: PyPI ``depth-anything-3==0.1.1`` (install with ``pip install --no-deps
depth-anything-3==0.1.1 addict einops``; benchmark-only, never a runtime dependency). Without
it the benchmark prints why and exits 0.

Config: DA3-Small (width 384, 12 blocks, 6 heads, MLP FFN, alternation from block 4,
outputs [5, 7, 9, 11]), one clip of 4 views at 224 x 224, float32, eval, no grad. Both
models see the same already-normalized images and the same weights (ours are loaded from
the reference's state dict, so the run also checks that the outputs agree). Runs are
interleaved (ours, reference, reference, ours, ...) after a warm-up; the figure is the
median of 5 runs each (the minimum is printed too: on a shared machine it is
the figure least disturbed by other processes).

    python benchmarks/backbones.py [--quick] [--json PATH] [--threads N] [--reps N] [--clock wall|cpu]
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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced run: 2 views at 112 x 112, median of 3")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON to PATH")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    ap.add_argument("--reps", type=int, default=0, help="timed runs per model (default 5, --quick 3)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall: elapsed time (default); cpu: process CPU time, steadier on a shared machine "
                    "(use with --threads 1, since idle-spinning threads count as CPU time)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    ref, why = _reference_small()
    if ref is None:
        print(f"SKIPPED: {why}")
        return 0

    views, size, reps = (2, 112, 3) if args.quick else (4, 224, 5)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    reps = args.reps or reps
    torch.manual_seed(0)
    with torch.no_grad():
        # Move every parameter off its init so the agreement check means something.
        for p in ref.parameters():
            p.add_(0.02 * torch.randn_like(p))
    ref.eval()
    ours = da3_small()
    ours.load_state_dict(ours.checkpoint_filter_fn(ref.state_dict()), strict=True)
    ours.eval()
    x = torch.randn(1, views, 3, size, size)

    def run_ours():
        return ours.forward_tokens(x, "first")

    def run_ref():
        return ref.get_intermediate_layers(x, ours.out_layers, ref_view_strategy="first")[0]

    with torch.inference_mode():
        a, b = run_ours(), run_ref()
        max_diff = max(
            max((fa - fb).abs().max().item() for fa, (fb, _) in zip(a.feats, b)),
            max((ca - cb).abs().max().item() for ca, (_, cb) in zip(a.cameras, b)),
        )
        t_ours: list[float] = []
        t_ref: list[float] = []
        for r in range(reps):
            # Alternate who goes first so drift (thermal, caches) hits both equally.
            pair = [(run_ours, t_ours), (run_ref, t_ref)]
            for fn, sink in pair if r % 2 == 0 else pair[::-1]:
                sink.extend(_time(fn, 1, clock))

    med_ours, med_ref = statistics.median(t_ours), statistics.median(t_ref)
    ratio = med_ours / med_ref
    # The minimum is the figure least disturbed by other processes on a shared machine.
    ratio_min = min(t_ours) / min(t_ref)
    res = {
        "benchmark": "da3_vit forward, CPU",
        "config": {"variant": "da3_small", "embed_dim": 384, "depth": 12, "batch": 1, "views": views,
                   "height": size, "width": size, "dtype": "float32", "reps": reps, "quick": args.quick,
                   "clock": args.clock},
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "ours_s": t_ours,
        "reference_s": t_ref,
        "ours_median_s": med_ours,
        "reference_median_s": med_ref,
        "ratio_ours_over_reference": ratio,
        "ratio_ours_over_reference_min": ratio_min,
        "max_abs_diff": max_diff,
        "reference": "depth-anything-3 0.1.1 DinoVisionTransformer.get_intermediate_layers",
    }
    print(f"DA3-Small encoder, 1 x {views} views at {size} x {size}, float32, {torch.get_num_threads()} threads, "
          f"median of {reps} interleaved runs, {args.clock} clock")
    print()
    print("| model | median forward (ms) | min forward (ms) | ratio ours/reference (median) | ratio (min) |")
    print("|---|---:|---:|---:|---:|")
    print(f"| uq4r da3_vit (da3_small) | {med_ours * 1e3:.1f} | {min(t_ours) * 1e3:.1f} | {ratio:.3f} | {ratio_min:.3f} |")
    print(f"| reference DA3 0.1.1 | {med_ref * 1e3:.1f} | {min(t_ref) * 1e3:.1f} | 1.000 | 1.000 |")
    print()
    print(f"max |ours - reference| over all outputs: {max_diff:.2e}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
