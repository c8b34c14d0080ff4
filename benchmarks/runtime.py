"""Runtime and memory scaling of UniQuery4R (the supplementary's runtime table), on any device.

Sweeps (paper protocol: warm-up 5, repeats 20, CUDA synchronization around every run):

1. encode time vs clip length T at a fixed resolution -> ms per view (linear fit, R^2);
2. encode time vs resolution at fixed T -> ms per image megapixel (linear fit, R^2);
3. sparse query sweep at fixed T and resolution, Q = 256 ... 120k decoded in chunks
   (``--chunk-size``, paper 30k): each repeat times one ``encode`` and one ``query``
   separately, the Q values interleaved round-robin -> decode ms per 1k queries (fit,
   R^2) and the coefficient of variation of the encode time across Q (encoding must not
   depend on Q);
4. dense decoding (``query_dense``, stride 1) at several resolutions;
5. peak memory of decoding at a large Q with and without chunking, against the peak of
   one chunk alone, and the largest difference between chunked and unchunked outputs.
   ``chunk_peak_ratio`` compares working memory: each peak less the bytes of the outputs
   that call returns (those grow with Q whatever the chunking; 120k tiny-model results
   are ~10 MB); the ratio of whole peaks is ``chunk_peak_ratio_with_outputs``.

Fits use the per-point median (robust on a shared machine); the tables also give mean
and std. Peak memory is the tensor peak above the held encoding: on GPU
``torch.cuda.max_memory_allocated``, on CPU the profiler's allocation trace (exact for
everything allocated through PyTorch's CPU allocator); the CPU RSS high-water mark is
shown beside it. Defaults: ``uq4r_tiny`` at 224 px on CPU, ``uq4r_paper`` at 504 px on
GPU; ``--dtype`` casts the whole model.

    python benchmarks/runtime.py [--quick | --smoke] [--config NAME] [--dtype fp32|bf16|fp16]
                                 [--json PATH] [--markdown PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _common as C  # noqa: E402
import torch  # noqa: E402

PAPER_A800_FP16 = {
    "encode_ms_T8_504": 359.76,
    "decode_ms_Q4096": 21.80,
    "decode_ms_per_1k": 4.18,
    "encode_ms_per_view": 45.70,
    "encode_ms_per_mp": 1260.0,
    "encode_cv_across_q": 0.0120,
}

TARGETS = {"decode_r2": 0.99, "encode_cv_across_q": 0.03, "chunk_peak_ratio": 1.25}


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _settings(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """Sweep settings from the mode (full / quick / smoke) and device, then explicit flags."""
    gpu = device.type == "cuda"
    if args.smoke:
        s = dict(
            size=28,
            views=2,
            t_list=[1, 2],
            res_list=[28, 42],
            q_list=[16, 64, 256],
            dense_list=[28, 42],
            memory_q=600,
            chunk_size=200,
            warmup=0,
            repeats=2,
        )
    elif args.quick:
        s = dict(
            size=112 if not gpu else 504,
            views=4 if not gpu else 8,
            t_list=[2, 4, 8],
            res_list=[56, 112, 168] if not gpu else [252, 364, 504],
            q_list=[256, 1024, 4096, 16384, 30000],
            dense_list=[56, 112] if not gpu else [252, 364],
            memory_q=60000,
            chunk_size=30000,
            warmup=1,
            repeats=3,
        )
    else:
        s = dict(
            size=224 if not gpu else 504,
            views=8,
            t_list=[2, 4, 8, 12, 16],
            res_list=[112, 168, 224, 280] if not gpu else [252, 364, 504, 518],
            q_list=[256, 1024, 4096, 8192, 16384, 30000, 60000, 120000],
            dense_list=[112, 168, 224] if not gpu else [252, 364, 504],
            memory_q=120000,
            chunk_size=30000,
            warmup=5,
            repeats=20,
        )
    for key in ("size", "views", "memory_q", "chunk_size", "warmup", "repeats"):
        if getattr(args, key) is not None:
            s[key] = getattr(args, key)
    for key in ("t_list", "res_list", "q_list", "dense_list"):
        if getattr(args, key) is not None:
            s[key] = _ints(getattr(args, key))
    return s


def _peak_mb(mem: dict[str, Any], key: str = "peak_bytes") -> float | None:
    v = mem.get(key)
    return None if v is None else v / 2**20


def _encode_vs_views(model, st: dict[str, Any], device: torch.device, dtype: torch.dtype):
    """Sweep 1: encode time vs clip length T at S x S -> (rows, linear fit or None)."""
    warmup, repeats, S = st["warmup"], st["repeats"], st["size"]
    rows_t = []
    for T in st["t_list"]:
        x = C.random_clip(T, S, S, device, dtype)
        ms = C.time_ms(lambda: model.encode(x), device, warmup, repeats)
        rows_t.append({"T": T, "H": S, "W": S, **{f"encode_{k}": v for k, v in C.summarize(ms).items()}})
    fit_t = C.linear_fit([r["T"] for r in rows_t], [r["encode_median"] for r in rows_t]) if len(rows_t) > 1 else None
    return rows_t, fit_t


def _encode_vs_resolution(model, st: dict[str, Any], device: torch.device, dtype: torch.dtype):
    """Sweep 2: encode time vs resolution at T views -> (rows, linear fit over megapixels or None)."""
    warmup, repeats, T0 = st["warmup"], st["repeats"], st["views"]
    rows_r = []
    for H in st["res_list"]:
        x = C.random_clip(T0, H, H, device, dtype)
        ms = C.time_ms(lambda: model.encode(x), device, warmup, repeats)
        rows_r.append(
            {
                "T": T0,
                "H": H,
                "W": H,
                "megapixels": H * H / 1e6,
                **{f"encode_{k}": v for k, v in C.summarize(ms).items()},
            }
        )
    fit_r = (
        C.linear_fit([r["megapixels"] for r in rows_r], [r["encode_median"] for r in rows_r])
        if len(rows_r) > 1
        else None
    )
    return rows_r, fit_r


def _sparse_query_sweep(model, st: dict[str, Any], x: torch.Tensor, device: torch.device, dtype: torch.dtype):
    """Sweep 3: encode and decode of clip ``x`` timed separately per Q, interleaved -> (rows, decode fit, encode CV).

    The Q values are interleaved round-robin (the order rotated every round), so slow drift of
    a shared machine, or the after-effects of one size's decode, spread over every Q instead of
    looking like a dependence of the encoding on Q.
    """
    warmup, repeats, chunk, T0, S = st["warmup"], st["repeats"], st["chunk_size"], st["views"], st["size"]
    target = T0 // 2  # sparse queries: source view 0 -> the middle view (one pair)
    qs = list(st["q_list"])
    batches = {}
    for Q in qs:
        uv, s, t = C.random_queries(Q, T0, device)
        batches[Q] = (uv.to(dtype), s, torch.full_like(t, target))
    enc_ms: dict[int, list[float]] = {Q: [] for Q in qs}
    dec_ms: dict[int, list[float]] = {Q: [] for Q in qs}
    for i in range(warmup + repeats):
        for Q in qs[i % len(qs) :] + qs[: i % len(qs)]:
            uv, s, t = batches[Q]
            enc, e = C.timed(lambda: model.encode(x), device)
            out, d = C.timed(lambda: model.query(enc, uv, s, t, chunk_size=chunk), device)
            if i >= warmup:
                enc_ms[Q].append(e)
                dec_ms[Q].append(d)
            del out  # free before the next size
            enc = None  # (a `del` would confuse the closures that read enc)
    rows_q = [
        {
            "mode": "S",
            "Q": Q,
            "chunks": -(-Q // chunk),
            "H": S,
            "W": S,
            **{f"encode_{k}": v for k, v in C.summarize(enc_ms[Q]).items()},
            **{f"decode_{k}": v for k, v in C.summarize(dec_ms[Q]).items()},
        }
        for Q in qs
    ]
    fit_q = C.linear_fit([r["Q"] / 1e3 for r in rows_q], [r["decode_median"] for r in rows_q])
    return rows_q, fit_q, C.coefficient_of_variation([r["encode_median"] for r in rows_q])


def _dense_sweep(model, st: dict[str, Any], device: torch.device, dtype: torch.dtype):
    """Sweep 4: dense decoding of every pixel at several resolutions -> (rows, decode fit or None)."""
    warmup, repeats, chunk, T0 = st["warmup"], st["repeats"], st["chunk_size"], st["views"]
    target = T0 // 2
    rows_d = []
    for H in st["dense_list"]:
        xd = C.random_clip(T0, H, H, device, dtype)
        enc_ms = C.time_ms(lambda: model.encode(xd), device, warmup, repeats)
        enc = model.encode(xd)
        dec_ms = C.time_ms(
            lambda: model.query_dense(enc, 0, target, stride=1, chunk_size=chunk), device, warmup, repeats
        )
        rows_d.append(
            {
                "mode": f"D-{H}^2",
                "Q": H * H,
                "chunks": -(-H * H // chunk),
                "H": H,
                "W": H,
                **{f"encode_{k}": v for k, v in C.summarize(enc_ms).items()},
                **{f"decode_{k}": v for k, v in C.summarize(dec_ms).items()},
            }
        )
        enc = None  # free before the next size (a `del` would confuse closures that read enc)
    fit_d = (
        C.linear_fit([r["Q"] / 1e3 for r in rows_d], [r["decode_median"] for r in rows_d]) if len(rows_d) > 1 else None
    )
    return rows_d, fit_d


def _chunk_memory(model, st: dict[str, Any], x: torch.Tensor, device: torch.device, dtype: torch.dtype):
    """Sweep 5: peak memory of decoding one chunk, Q chunked and Q unchunked (the encoding of ``x`` held, not counted).

    Returns (the memory table, working chunked / one chunk, working unchunked / one chunk, whole peaks
    chunked / one chunk).
    """
    chunk, T0 = st["chunk_size"], st["views"]
    enc = model.encode(x)
    Qm = st["memory_q"]
    uv, s, t = C.random_queries(Qm, T0, device, seed=1)
    uv, t = uv.to(dtype), torch.full_like(t, T0 // 2)
    out_one, mem_one = C.peak_memory(
        lambda: model.query(enc, uv[:, :chunk], s[:, :chunk], t[:, :chunk], chunk_size=chunk), device
    )
    out_c, mem_c = C.peak_memory(lambda: model.query(enc, uv, s, t, chunk_size=chunk), device)
    out_u, mem_u = C.peak_memory(lambda: model.query(enc, uv, s, t, chunk_size=Qm), device)
    diffs = {k: (a.float() - b.float()).abs().max().item() for (k, a), (_, b) in zip(out_c.items(), out_u.items())}
    # the returned outputs grow with Q whatever the chunking (the caller asked for them);
    # the working memory of decoding is the peak above them
    for mem, out in ((mem_one, out_one), (mem_c, out_c), (mem_u, out_u)):
        mem["output_bytes"] = sum(v.numel() * v.element_size() for _, v in out.items())
        mem["working_bytes"] = mem["peak_bytes"] - mem["output_bytes"]
    memory = {"Q": Qm, "chunk_size": chunk, "method": mem_c["method"]}
    for name, mem in (("one_chunk", mem_one), ("chunked", mem_c), ("unchunked", mem_u)):
        memory[f"{name}_peak_mb"] = _peak_mb(mem)
    for kind, key in (("output", "output_bytes"), ("working", "working_bytes"), ("rss_peak", "rss_peak_bytes")):
        for name, mem in (("one_chunk", mem_one), ("chunked", mem_c), ("unchunked", mem_u)):
            memory[f"{name}_{kind}_mb"] = _peak_mb(mem, key)
    memory["max_abs_diff_per_output"] = diffs
    ratios = (
        mem_c["working_bytes"] / mem_one["working_bytes"],
        mem_u["working_bytes"] / mem_one["working_bytes"],
        mem_c["peak_bytes"] / mem_one["peak_bytes"],
    )
    return memory, ratios


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run every sweep -> the result dict (figures, fits, raw rows, machine, settings)."""
    device, dtype, config = C.setup(args)
    st = _settings(args, device)
    torch.manual_seed(0)
    model = C.build_model(config, device, dtype, args.override)
    T0, S = st["views"], st["size"]
    res: dict[str, Any] = {"config": config, "dtype": args.dtype, "settings": st, "machine": C.machine_info(device)}
    with torch.inference_mode():
        rows_t, fit_t = _encode_vs_views(model, st, device, dtype)
        rows_r, fit_r = _encode_vs_resolution(model, st, device, dtype)
        x = C.random_clip(T0, S, S, device, dtype)
        rows_q, fit_q, enc_cv = _sparse_query_sweep(model, st, x, device, dtype)
        rows_d, fit_d = _dense_sweep(model, st, device, dtype)
        memory, (chunk_ratio, unchunked_ratio, with_outputs_ratio) = _chunk_memory(model, st, x, device, dtype)
    res.update(_precision_sweep(model, st, device, dtype, C.precision_list(args.precision, device)))
    res.update(
        {
            "decode_ms_per_1k": fit_q["slope"],
            "decode_intercept_ms": fit_q["intercept"],
            "decode_r2": fit_q["r2"],
            "encode_cv_across_q": enc_cv,
            "chunk_peak_ratio": chunk_ratio,
            "unchunked_peak_ratio": unchunked_ratio,
            "chunk_peak_ratio_with_outputs": with_outputs_ratio,
            "chunk_max_abs_diff": max(memory["max_abs_diff_per_output"].values()),
            "encode_ms_per_view": fit_t["slope"] if fit_t else None,
            "encode_views_r2": fit_t["r2"] if fit_t else None,
            "encode_ms_per_mp": fit_r["slope"] if fit_r else None,
            "encode_resolution_r2": fit_r["r2"] if fit_r else None,
            "dense_ms_per_1k": fit_d["slope"] if fit_d else None,
            "dense_r2": fit_d["r2"] if fit_d else None,
            "memory": memory,
            "encode_vs_views": rows_t,
            "encode_vs_resolution": rows_r,
            "query_sweep": rows_q + rows_d,
            "targets": {
                "decode_r2 >= 0.99": fit_q["r2"] >= TARGETS["decode_r2"],
                "encode_cv_across_q <= 0.03": enc_cv <= TARGETS["encode_cv_across_q"],
                "chunk_peak_ratio <= 1.25": chunk_ratio <= TARGETS["chunk_peak_ratio"],
            },
            "paper_a800_fp16": PAPER_A800_FP16,
        }
    )
    return res


def _precision_sweep(
    model, st: dict[str, Any], device: torch.device, dtype: torch.dtype, precisions: list[str]
) -> dict[str, Any]:
    """Encode (T, S x S) and decode (one chunk, the largest Q <= chunk) in every precision, interleaved run by run."""
    T0, S = st["views"], st["size"]
    Q = max([q for q in st["q_list"] if q <= st["chunk_size"]] or [min(st["q_list"])])
    x = C.random_clip(T0, S, S, device, dtype)
    uv, s, t = C.random_queries(Q, T0, device)
    t = torch.full_like(t, T0 // 2)
    encs: dict[str, Any] = {}

    def enc_fn(p: str):
        def fn() -> Any:
            with C.precision_region(p, device, model):
                encs[p] = model.encode(x)

        return fn

    def dec_fn(p: str):
        def fn() -> Any:
            with C.precision_region(p, device, model):
                return model.query(encs[p], uv.to(dtype), s, t, chunk_size=Q)

        return fn

    ms: dict[str, dict[str, list[float]]] = {p: {"encode": [], "decode": []} for p in precisions}
    with torch.inference_mode():
        for _ in range(max(1, st["warmup"])):
            for p in precisions:
                enc_fn(p)(), dec_fn(p)()
        for _ in range(st["repeats"]):
            for p in precisions:
                ms[p]["encode"].append(C.timed(enc_fn(p), device)[1])
                ms[p]["decode"].append(C.timed(dec_fn(p), device)[1])
        ref = dec_fn(precisions[0])()
        diffs = {
            p: {k: float((v.float() - dict(ref.items())[k].float()).abs().max()) for k, v in dec_fn(p)().items()}
            for p in precisions
        }
    rows = [
        {
            "precision": p,
            "T": T0,
            "H": S,
            "W": S,
            "Q": Q,
            **{f"encode_{k}": v for k, v in C.summarize(ms[p]["encode"]).items()},
            **{f"decode_{k}": v for k, v in C.summarize(ms[p]["decode"]).items()},
            "max_abs_diff_vs_first": max(diffs[p].values()),
        }
        for p in precisions
    ]
    out: dict[str, Any] = {"precision_sweep": rows, "precision_max_abs_diff_per_output": diffs}
    med = {r["precision"]: r for r in rows}
    if "fp32" in med and "bf16" in med:
        out["bf16_speedup_encode"] = med["fp32"]["encode_median"] / med["bf16"]["encode_median"]
        out["bf16_speedup_decode"] = med["fp32"]["decode_median"] / med["bf16"]["decode_median"]
    return out


def _pm(r: dict[str, Any], key: str) -> str:
    return f"{r[key + '_mean']:.2f} ± {r[key + '_std']:.2f} (med {r[key + '_median']:.2f})"


def _sweep_tables(res: dict[str, Any]) -> tuple[str, str, str]:
    """Tables of encode vs views, encode vs resolution, encode / decode vs query count."""
    t1 = C.markdown_table(
        ["T", "H x W", "encode ms"], [[r["T"], f"{r['H']}x{r['W']}", _pm(r, "encode")] for r in res["encode_vs_views"]]
    )
    t2 = C.markdown_table(
        ["T", "H x W", "encode ms"],
        [[r["T"], f"{r['H']}x{r['W']}", _pm(r, "encode")] for r in res["encode_vs_resolution"]],
    )
    t3 = C.markdown_table(
        ["mode", "Q (chunks)", "H x W", "encode ms", "query decode ms"],
        [
            [r["mode"], f"{r['Q']:,} ({r['chunks']})", f"{r['H']}x{r['W']}", _pm(r, "encode"), _pm(r, "decode")]
            for r in res["query_sweep"]
        ],
    )
    return t1, t2, t3


def _fits_table(res: dict[str, Any]) -> str:
    """The fitted figures beside the paper's (A800 FP16, DA3-Giant)."""

    def f(v: Any, spec: str = ".3f") -> str:
        return "n/a" if v is None else format(v, spec)

    return C.markdown_table(
        ["figure", "measured", "paper (A800 FP16, DA3-Giant)"],
        [
            [
                "encode ms per view",
                f"{f(res['encode_ms_per_view'], '.2f')} (R^2 {f(res['encode_views_r2'])})",
                "45.70 (R^2 0.995)",
            ],
            [
                "encode ms per image MP",
                f"{f(res['encode_ms_per_mp'], '.1f')} (R^2 {f(res['encode_resolution_r2'])})",
                "1260 (R^2 0.995)",
            ],
            [
                "decode ms per 1k queries",
                f"{res['decode_ms_per_1k']:.2f} (R^2 {res['decode_r2']:.4f})",
                "4.18 (R^2 1.000)",
            ],
            [
                "dense decode ms per 1k queries",
                f"{f(res['dense_ms_per_1k'], '.2f')} (R^2 {f(res['dense_r2'], '.4f')})",
                "R^2 0.999",
            ],
            ["encode CV across Q", f"{100 * res['encode_cv_across_q']:.2f} %", "1.20 %"],
        ],
    )


def _memory_section(res: dict[str, Any]) -> tuple[str, str]:
    """The peak-memory table of decoding and the line of ratios and targets under it."""
    mem = res["memory"]
    t4 = C.markdown_table(
        [
            "decoding",
            "Q",
            "chunk",
            "tensor peak MB",
            "returned outputs MB",
            "working MB (peak - outputs)",
            "RSS peak MB",
        ],
        [
            [
                name,
                q,
                c,
                mem[f"{key}_peak_mb"],
                mem.get(f"{key}_output_mb"),
                mem.get(f"{key}_working_mb"),
                mem[f"{key}_rss_peak_mb"],
            ]
            for name, key, q, c in (
                ("one chunk", "one_chunk", min(mem["chunk_size"], mem["Q"]), mem["chunk_size"]),
                ("chunked", "chunked", mem["Q"], mem["chunk_size"]),
                ("unchunked", "unchunked", mem["Q"], mem["Q"]),
            )
        ],
    )
    ok = ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in res["targets"].items())
    with_out = res.get("chunk_peak_ratio_with_outputs")
    tail = (
        f"chunked / one-chunk working memory = **{res['chunk_peak_ratio']:.3f}** (unchunked / one-chunk "
        f"{res['unchunked_peak_ratio']:.2f}; whole peaks incl. the returned outputs: "
        f"{'n/a' if with_out is None else f'{with_out:.3f}'}); chunked vs unchunked max |diff| = {res['chunk_max_abs_diff']:.3g}. "
        f"Peak method: {mem['method']}.\n\nTargets: {ok}"
    )
    return t4, tail


def _precision_table(res: dict[str, Any]) -> str:
    """Encode / decode times per precision and the bf16 speed-up when both ran."""
    t5 = C.markdown_table(
        ["precision", "T", "H x W", "Q", "encode ms", "decode ms", "max |diff| vs first"],
        [
            [
                r["precision"],
                r["T"],
                f"{r['H']}x{r['W']}",
                f"{r['Q']:,}",
                _pm(r, "encode"),
                _pm(r, "decode"),
                f"{r['max_abs_diff_vs_first']:.3g}",
            ]
            for r in res.get("precision_sweep", [])
        ],
    )
    if "bf16_speedup_decode" in res:
        t5 += (
            f"\n\nbf16 speed-up (interleaved): encode {res['bf16_speedup_encode']:.2f}x, "
            f"decode {res['bf16_speedup_decode']:.2f}x"
        )
    return t5


def to_markdown(res: dict[str, Any]) -> str:
    """The result dict -> markdown: the three sweeps, the fits and the memory table."""
    st = res["settings"]
    head = (
        C.result_heading("runtime.py", res)
        + f"; warm-up {st['warmup']}, repeats {st['repeats']}, chunk {st['chunk_size']}"
    )
    t1, t2, t3 = _sweep_tables(res)
    t4, tail = _memory_section(res)
    return "\n\n".join(
        [
            head,
            "Encode vs clip length",
            t1,
            "Encode vs resolution",
            t2,
            "Encode / decode vs query count",
            t3,
            "Fits (medians)",
            _fits_table(res),
            "Peak memory of decoding",
            t4,
            tail,
            "Precisions (uq4r.runtime.precision regions, interleaved)",
            _precision_table(res),
        ]
    )


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    C.add_common_args(ap)
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--size", type=int, default=None, help="H = W of the view/query sweeps")
    ap.add_argument("--views", type=int, default=None, help="T of the resolution/query sweeps")
    ap.add_argument("--chunk-size", dest="chunk_size", type=int, default=None)
    ap.add_argument("--memory-q", dest="memory_q", type=int, default=None)
    ap.add_argument("--t-list", dest="t_list", default=None, help="comma-separated clip lengths")
    ap.add_argument("--res-list", dest="res_list", default=None, help="comma-separated resolutions")
    ap.add_argument("--q-list", dest="q_list", default=None, help="comma-separated query counts")
    ap.add_argument("--dense-list", dest="dense_list", default=None, help="comma-separated dense resolutions")
    args = ap.parse_args(argv)
    res = run(args)
    return C.emit(res, to_markdown(res), args.json, args.markdown)


if __name__ == "__main__":
    raise SystemExit(main())
