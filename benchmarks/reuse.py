"""Encode-once reuse: every ordered (source, target) pair of an N-view clip from one encoding.

UniQuery4R encodes the N-view clip once and answers all N(N-1) ordered pairs from that
encoding (one ``query`` call with mixed (s, t)). The pairwise design the paper contrasts
with re-encodes a 2-view clip [source, target] for every pair and decodes s=0 -> t=1.
Both jobs decode the same number of queries per pair (default 1024, same uv).

Reported: the speed-up of the encoding work (sum of the pairwise encodes / the one
N-view encode) and of the whole job (encode + decode). A job is repeated ``--repeats``
times after ``--warmup`` untimed jobs; figures are medians over the repeats. With
``--pair-batch K`` the pairwise baseline encodes K pairs per call as a batch (a fairer
throughput baseline on a GPU); the default 1 re-encodes pair by pair.

    python benchmarks/reuse.py [--quick | --smoke] [--views 8] [--queries-per-pair 1024]
                               [--json PATH] [--markdown PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _common as C  # noqa: E402
import torch  # noqa: E402

TARGET_ENCODE_SPEEDUP = 10.0


def ordered_pairs(n: int) -> torch.Tensor:
    """All N(N-1) ordered (source, target) pairs with source != target -> (N(N-1), 2) long."""
    if n < 2:
        raise ValueError(f"need at least 2 views for a pair, got {n}")
    s, t = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    keep = s != t
    return torch.stack([s[keep], t[keep]], dim=1)


def _settings(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    gpu = device.type == "cuda"
    if args.smoke:
        s = dict(views=3, size=28, queries_per_pair=16, warmup=0, repeats=1)
    elif args.quick:
        s = dict(views=8, size=112 if not gpu else 504, queries_per_pair=1024, warmup=1, repeats=2)
    else:
        s = dict(views=8, size=224 if not gpu else 504, queries_per_pair=1024, warmup=2, repeats=15)
    for key in ("views", "size", "queries_per_pair", "warmup", "repeats"):
        if getattr(args, key) is not None:
            s[key] = getattr(args, key)
    s["pair_batch"] = args.pair_batch
    return s


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time both jobs -> result dict (speed-ups, per-job medians, machine, settings)."""
    device, dtype, config = C.setup(args)
    st = _settings(args, device)
    if st["pair_batch"] < 1:
        raise ValueError(f"--pair-batch must be >= 1, got {st['pair_batch']}")
    torch.manual_seed(0)
    model = C.build_model(config, device, dtype, args.override)
    N, S, qpp = st["views"], st["size"], st["queries_per_pair"]
    pairs = ordered_pairs(N)
    P = pairs.shape[0]
    clip = C.random_clip(N, S, S, device, dtype)
    g = torch.Generator().manual_seed(0)
    uv_pair = (torch.rand(1, qpp, 2, generator=g) * 2 - 1).to(device=device, dtype=dtype)
    # one call answers every pair: queries laid out pair after pair, the same uv for each pair
    uv_all = uv_pair.repeat(1, P, 1)
    s_all = pairs[:, 0].repeat_interleave(qpp)[None].to(device)
    t_all = pairs[:, 1].repeat_interleave(qpp)[None].to(device)
    s_pair = torch.zeros(1, qpp, dtype=torch.long, device=device)
    t_pair = torch.ones(1, qpp, dtype=torch.long, device=device)
    K = st["pair_batch"]
    precisions = C.precision_list(args.precision, device)

    def once(p: str) -> dict[str, float]:
        with C.precision_region(p, device, model):
            enc, e = C.timed(lambda: model.encode(clip), device)
            _, d = C.timed(lambda: model.query(enc, uv_all, s_all, t_all), device)
        enc = None  # free before the next size (a `del` would confuse closures that read enc)
        return {"encode": e, "decode": d}

    def pairwise(p: str) -> dict[str, float]:
        with C.precision_region(p, device, model):
            return _pairwise()

    def _pairwise() -> dict[str, float]:
        e_tot = d_tot = 0.0
        for i in range(0, P, K):
            idx = pairs[i : i + K].to(device)  # (k, 2)
            k = idx.shape[0]
            two = clip[0][idx]  # (k, 2, 3, H, W): [source, target] per pair
            enc, e = C.timed(lambda: model.encode(two), device)
            _, d = C.timed(
                lambda: model.query(enc, uv_pair.expand(k, -1, -1), s_pair.expand(k, -1), t_pair.expand(k, -1)), device
            )
            e_tot += e
            d_tot += d
            enc = None  # free before the next size (a `del` would confuse closures that read enc)
        return {"encode": e_tot, "decode": d_tot}

    all_runs: dict[str, dict[str, list[dict[str, float]]]] = {p: {"once": [], "pairwise": []} for p in precisions}
    with torch.inference_mode():
        for i in range(st["warmup"] + st["repeats"]):
            # alternate the jobs (and precisions) so drifting machine load hits all alike
            for p in precisions:
                a, b = once(p), pairwise(p)
                if i >= st["warmup"]:
                    all_runs[p]["once"].append(a)
                    all_runs[p]["pairwise"].append(b)

    def med(runs: dict[str, list[dict[str, float]]], job: str, key: str) -> float:
        if key == "total":
            return statistics.median(r["encode"] + r["decode"] for r in runs[job])
        return statistics.median(r[key] for r in runs[job])

    per: dict[str, Any] = {}
    for p, runs_p in all_runs.items():
        f = {job: {k: med(runs_p, job, k) for k in ("encode", "decode", "total")} for job in runs_p}
        per[p] = {
            "median_ms": f,
            "encode_speedup": f["pairwise"]["encode"] / f["once"]["encode"],
            "end_to_end_speedup": f["pairwise"]["total"] / f["once"]["total"],
        }
    # today's keys come from the first precision (fp32 by default), so earlier runs compare
    runs = all_runs[precisions[0]]
    fig = per[precisions[0]]["median_ms"]
    enc_speedup = per[precisions[0]]["encode_speedup"]
    out = {
        "precisions": precisions,
        "per_precision": per,
        "config": config,
        "dtype": args.dtype,
        "settings": st,
        "machine": C.machine_info(device),
        "num_pairs": P,
        "queries_total": P * qpp,
        "encode_speedup": enc_speedup,
        "end_to_end_speedup": fig["pairwise"]["total"] / fig["once"]["total"],
        "decode_ratio": fig["pairwise"]["decode"] / fig["once"]["decode"],
        "ideal_view_encode_ratio": 2 * P / N,
        "median_ms": fig,
        "runs_ms": runs,
        "targets": {f"encode_speedup >= {TARGET_ENCODE_SPEEDUP:g}": enc_speedup >= TARGET_ENCODE_SPEEDUP},
    }
    if "fp32" in per and "bf16" in per:
        out["bf16_speedup_once_total"] = (
            per["fp32"]["median_ms"]["once"]["total"] / per["bf16"]["median_ms"]["once"]["total"]
        )
    return out


def to_markdown(res: dict[str, Any]) -> str:
    """Result dict -> markdown table of both jobs and the speed-ups."""
    st, f = res["settings"], res["median_ms"]
    N, P = st["views"], res["num_pairs"]
    head = (
        C.result_heading("reuse.py", res) + "; "
        f"N = {N} views at {st['size']}x{st['size']}, {P} ordered pairs x {st['queries_per_pair']} queries; "
        f"median of {st['repeats']} jobs after {st['warmup']} warm-up"
    )
    table = C.markdown_table(
        ["job", "encodes", "encode ms", "decode ms", "total ms"],
        [
            [
                f"encode once ({N} views), one mixed-pair query call",
                1,
                f["once"]["encode"],
                f["once"]["decode"],
                f["once"]["total"],
            ],
            [
                f"re-encode 2 views per pair (batch {st['pair_batch']})",
                -(-P // st["pair_batch"]),
                f["pairwise"]["encode"],
                f["pairwise"]["decode"],
                f["pairwise"]["total"],
            ],
        ],
    )
    tail = (
        f"encoding speed-up **{res['encode_speedup']:.2f}x** (views encoded: {2 * P} vs {N}, "
        f"ratio {res['ideal_view_encode_ratio']:.1f}); end-to-end speed-up **{res['end_to_end_speedup']:.2f}x**; "
        f"decode time ratio {res['decode_ratio']:.2f}. Targets: "
        + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in res["targets"].items())
    )
    per = C.markdown_table(
        [
            "precision",
            "once: encode ms",
            "once: decode ms",
            "pairwise: total ms",
            "encode speed-up",
            "end-to-end speed-up",
        ],
        [
            [
                p,
                r["median_ms"]["once"]["encode"],
                r["median_ms"]["once"]["decode"],
                r["median_ms"]["pairwise"]["total"],
                f"{r['encode_speedup']:.2f}x",
                f"{r['end_to_end_speedup']:.2f}x",
            ]
            for p, r in res.get("per_precision", {}).items()
        ],
    )
    return "\n\n".join([head, table, tail, "Per precision (uq4r.runtime.precision regions)", per])


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    C.add_common_args(ap)
    ap.add_argument("--views", type=int, default=None, help="N (default 8)")
    ap.add_argument("--size", type=int, default=None, help="H = W")
    ap.add_argument("--queries-per-pair", dest="queries_per_pair", type=int, default=None)
    ap.add_argument("--pair-batch", dest="pair_batch", type=int, default=1, help="pairs per baseline encode call")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args(argv)
    res = run(args)
    return C.emit(res, to_markdown(res), args.json, args.markdown)


if __name__ == "__main__":
    raise SystemExit(main())
