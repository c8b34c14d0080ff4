"""Shared helpers of the benchmark scripts: devices, timing, fits, peak memory, machine, output.

The scripts in this folder are run as files (``python benchmarks/runtime.py``), so they
import this module by its bare name; nothing here is part of the ``uq4r`` package.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# The CPU profiler (used for tensor peak memory) logs start/stop lines through kineto; keep them out of tables.
# uq4r itself is imported inside the helpers that use it: predict_video.py imports this module in a parent
# process that only runs checkouts through PYTHONPATH and need not have uq4r importable.
os.environ.setdefault("KINETO_LOG_LEVEL", "5")

import torch  # noqa: E402
from torch import Tensor  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

__all__ = [
    "DTYPES",
    "resolve_device",
    "resolve_dtype",
    "synchronize",
    "time_ms",
    "timed",
    "summarize",
    "linear_fit",
    "coefficient_of_variation",
    "peak_memory",
    "machine_info",
    "build_model",
    "random_clip",
    "random_queries",
    "markdown_table",
    "write_json",
    "precision_list",
    "precision_region",
]

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(name: str = "auto") -> torch.device:
    """'auto' | 'cpu' | 'cuda[:i]' -> torch.device ('auto' picks CUDA when available)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device '{name}' requested but CUDA is not available")
    return dev


def resolve_dtype(name: str) -> torch.dtype:
    """'fp32' | 'bf16' | 'fp16' -> torch.dtype."""
    if name not in DTYPES:
        raise KeyError(f"unknown dtype '{name}'; choose one of {sorted(DTYPES)}")
    return DTYPES[name]


def synchronize(device: torch.device) -> None:
    """Wait for queued kernels on ``device`` (no-op on CPU) so wall-clock time covers the work."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[], Any], device: torch.device, warmup: int = 5, repeats: int = 20) -> list[float]:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed -> per-run milliseconds."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got repeats={repeats}, warmup={warmup}")
    for _ in range(warmup):
        fn()
    synchronize(device)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def timed(fn: Callable[[], Any], device: torch.device) -> tuple[Any, float]:
    """Run ``fn`` once (synchronized) -> (its result, milliseconds)."""
    synchronize(device)
    t0 = time.perf_counter()
    out = fn()
    synchronize(device)
    return out, (time.perf_counter() - t0) * 1e3


def summarize(ms: Sequence[float]) -> dict[str, float]:
    """Per-run times -> {mean, std, median, min, n} in ms (std 0 for a single run)."""
    if not ms:
        raise ValueError("no timings to summarize")
    return {
        "mean": statistics.fmean(ms),
        "std": statistics.stdev(ms) if len(ms) > 1 else 0.0,
        "median": statistics.median(ms),
        "min": min(ms),
        "n": len(ms),
    }


def linear_fit(x: Sequence[float], y: Sequence[float]) -> dict[str, float]:
    """Least-squares y = slope * x + intercept -> {slope, intercept, r2} (r2 = 1 - SS_res / SS_tot)."""
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"linear_fit needs >= 2 paired points, got {len(x)} x and {len(y)} y")
    mx, my = statistics.fmean(x), statistics.fmean(y)
    sxx = sum((a - mx) ** 2 for a in x)
    if sxx == 0:
        raise ValueError("linear_fit needs at least two distinct x values")
    slope = sum((a - mx) * (b - my) for a, b in zip(x, y)) / sxx
    intercept = my - slope * mx
    ss_tot = sum((b - my) ** 2 for b in y)
    ss_res = sum((b - (slope * a + intercept)) ** 2 for a, b in zip(x, y))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    return {"slope": slope, "intercept": intercept, "r2": r2}


def coefficient_of_variation(values: Sequence[float]) -> float:
    """Population std / mean of ``values`` (0 for one value)."""
    if not values:
        raise ValueError("no values")
    if len(values) == 1:
        return 0.0
    return statistics.pstdev(values) / statistics.fmean(values)


# -- peak memory --------------------------------------------------------------------------
def _cpu_tensor_peak(fn: Callable[[], Any]) -> tuple[Any, int]:
    """Peak of live bytes allocated through PyTorch's CPU allocator while ``fn`` runs.

    The profiler records every allocation and free of the c10 CPU allocator (including
    workspaces inside native kernels such as attention), so the running sum of signed
    sizes is the exact live-tensor curve; its maximum is the peak above the start.
    """
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        result = fn()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events() if e.name() == "[memory]")
    live = peak = 0
    for _, nbytes in events:
        live += nbytes
        peak = max(peak, live)
    return result, peak


def _read_status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _rss_peak(fn: Callable[[], Any]) -> tuple[Any, int | None]:
    """Peak RSS above the RSS at the start (Linux: VmHWM after resetting it via clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # "5" resets the peak-RSS high-water mark (Linux >= 4.0)
    except OSError:
        return fn(), None
    start = _read_status_kb("VmRSS")
    result = fn()
    hwm = _read_status_kb("VmHWM")
    if start is None or hwm is None:
        return result, None
    return result, max(hwm - start, 0) * 1024


def peak_memory(fn: Callable[[], Any], device: torch.device) -> tuple[Any, dict[str, Any]]:
    """Run ``fn`` once -> (its result, {peak_bytes, rss_peak_bytes, method}).

    ``peak_bytes`` is the peak of tensor memory above what was allocated when ``fn`` began:
    ``torch.cuda.max_memory_allocated`` on GPU, the profiler's allocation trace on CPU.
    On CPU ``rss_peak_bytes`` (process resident-set high-water mark above the start) is
    reported too; it also counts allocator caching, so it is the noisier figure.
    """
    if device.type == "cuda":
        synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        result = fn()
        synchronize(device)
        return result, {
            "peak_bytes": torch.cuda.max_memory_allocated(device) - base,
            "rss_peak_bytes": None,
            "method": "torch.cuda.max_memory_allocated",
        }
    holder: dict[str, Any] = {}

    def traced() -> Any:
        res, holder["peak"] = _cpu_tensor_peak(fn)
        return res

    result, rss = _rss_peak(traced)
    return result, {"peak_bytes": holder["peak"], "rss_peak_bytes": rss, "method": "profiler allocation trace (CPU)"}


# -- machine and model --------------------------------------------------------------------
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _malloc_state() -> str:
    from uq4r.runtime.malloc import tuned_settings  # on first use (see the top)

    return "tuned (uq4r.runtime.malloc)" if tuned_settings() else "default"


def add_common_args(ap: Any) -> None:
    """The flags every model benchmark shares (what ``setup`` and ``emit`` read).

    ``--quick`` / ``--smoke`` (reduced / tiniest sweep), ``--config``, ``--override``,
    ``--device``, ``--dtype``, ``--threads``, ``--malloc`` and the ``--json`` / ``--markdown``
    outputs.
    """
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="reduced sweep (seconds to a minute on 2 CPU cores)")
    mode.add_argument("--smoke", action="store_true", help="tiniest sweep, for the test suite")
    ap.add_argument("--config", default=None, help="model config (default uq4r_tiny on CPU, uq4r_paper on GPU)")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dtype", default="fp32", choices=sorted(DTYPES))
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    ap.add_argument(
        "--precision",
        default="fp32,bf16",
        help="comma-separated inference precisions compared in one run (fp32, bf16, auto: uq4r.runtime.precision's "
        "autocast region with the sensitive parts fp32; default fp32,bf16)",
    )
    ap.add_argument(
        "--malloc",
        choices=("tuned", "default"),
        default="tuned",
        help="CPU only: keep freed memory for reuse (uq4r.runtime.malloc.tune_cpu_malloc) or glibc's defaults",
    )
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--markdown", metavar="PATH")


def precision_list(spec: str, device: torch.device) -> list[str]:
    """'fp32,bf16' / 'auto' ... -> resolved precision names in order, duplicates dropped (ValueError for unknown names)."""
    from uq4r.runtime.precision import precision_name, resolve_precision  # on first use (see the top)

    names: list[str] = []
    for part in str(spec).split(","):
        if part.strip():
            name = precision_name(resolve_precision(part.strip(), device))
            if name not in names:
                names.append(name)
    if not names:
        raise ValueError(f"--precision names no precision: '{spec}'")
    return names


def precision_region(name: str, device: torch.device, model: torch.nn.Module | None = None) -> Any:
    """The region that runs ``model`` calls in precision ``name`` ('fp32' | 'bf16')."""
    from uq4r.runtime.precision import inference_precision, resolve_precision  # on first use (see the top)

    return inference_precision(resolve_precision(name, device), device, model)


def machine_info(device: torch.device) -> dict[str, Any]:
    """Description of the machine a result came from (cores, threads, torch, GPU, load)."""
    info: dict[str, Any] = {
        "device": str(device),
        "cpu": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "malloc": _malloc_state(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "time": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }
    try:
        info["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        info["load_average_1_5_15"] = None
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    return info


def result_heading(script: str, res: dict[str, Any]) -> str:
    """Markdown heading naming the script, config, dtype and the machine a result came from."""
    m = res["machine"]
    return (
        f"### {script}: `{res['config']}` {res['dtype']} on {m['device']} ({m.get('gpu', m['cpu'])}, "
        f"{m['logical_cores']} logical cores, {m['torch_threads']} torch threads, torch {m['torch']}, "
        f"malloc {m.get('malloc', 'default')}; load avg {m['load_average_1_5_15']})"
    )


def build_model(
    config: str, device: torch.device, dtype: torch.dtype, overrides: Sequence[str] = ()
) -> torch.nn.Module:
    """Build ``config`` (name or YAML path, dotlist ``overrides``) in eval mode on ``device`` in ``dtype``.

    The whole model is cast (weights and activations in ``dtype``), so the figures are the
    cost of low-precision inference rather than of autocast's per-op casting.
    """
    from uq4r.config import load_config  # on first use (see the top)
    from uq4r.factory import create_model

    model = create_model(load_config(config, list(overrides)))
    return model.eval().to(device=device, dtype=dtype)


def random_clip(T: int, H: int, W: int, device: torch.device, dtype: torch.dtype, seed: int = 0) -> Tensor:
    """A random clip (1, T, 3, H, W) in [0, 1] (timing does not depend on image content)."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, T, 3, H, W, generator=g).to(device=device, dtype=dtype)


def random_queries(
    Q: int, num_views: int, device: torch.device, pairs: Tensor | None = None, seed: int = 0
) -> tuple[Tensor, Tensor, Tensor]:
    """Q random sub-pixel queries -> uv (1, Q, 2) float32 in (-1, 1), s, t (1, Q) long.

    Without ``pairs`` every query uses source 0 and target ``num_views // 2`` (one pair,
    as in the paper's sparse sweep); with ``pairs`` (P, 2) the queries are split evenly
    over the listed (s, t) pairs.
    """
    if Q < 0:
        raise ValueError(f"Q must be >= 0, got {Q}")
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(1, Q, 2, generator=g) * 2 - 1
    if pairs is None:
        s = torch.zeros(1, Q, dtype=torch.long)
        t = torch.full((1, Q), num_views // 2, dtype=torch.long)
    else:
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise ValueError(f"pairs must be (P, 2), got {tuple(pairs.shape)}")
        idx = torch.arange(Q) * pairs.shape[0] // max(Q, 1)
        s, t = pairs[idx, 0][None].long(), pairs[idx, 1][None].long()
    return uv.to(device), s.to(device), t.to(device)


# -- output -------------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.3g}"
        return f"{v:.2f}" if abs(v) >= 10 else f"{v:.3f}"
    return str(v)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Headers + rows -> a GitHub markdown table (floats rounded for reading)."""
    for r in rows:
        if len(r) != len(headers):
            raise ValueError(f"row {r} has {len(r)} cells for {len(headers)} headers")
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, creating parent folders."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def emit(res: dict, md: str, json_path: str | None, markdown_path: str | None) -> int:
    """Print the markdown tables and write the figures (--json) and tables (--markdown) -> exit code 0."""
    print(md)
    if json_path:
        write_json(json_path, res)
    if markdown_path:
        Path(markdown_path).parent.mkdir(parents=True, exist_ok=True)
        Path(markdown_path).write_text(md + "\n")
    return 0


def setup(args: Any) -> tuple[torch.device, torch.dtype, str]:
    """Apply --threads and --malloc; resolve --device, --dtype and --config (tiny on CPU, paper-sized on GPU)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if getattr(args, "malloc", "tuned") == "tuned" and device.type == "cpu":
        from uq4r.runtime.malloc import tune_cpu_malloc  # on first use (see the top)

        tune_cpu_malloc()
    dtype = resolve_dtype(args.dtype)
    return device, dtype, args.config or ("uq4r_paper" if device.type == "cuda" else "uq4r_tiny")
