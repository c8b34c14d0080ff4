"""Where a Predictor's model comes from (a model, a config name, a checkpoint) and how many CPU threads it gets."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import torch

from uq4r.factory import create_model, load_model
from uq4r.model import UniQuery4R

__all__ = ["is_checkpoint_path", "load_predict_model", "free_cpu_threads"]


def is_checkpoint_path(x: Any) -> bool:
    """True for a str / path naming a checkpoint file (.pt/.pth/.ckpt/.bin, or any existing non-YAML file)."""
    if not isinstance(x, (str, os.PathLike)):
        return False
    p = Path(x)
    return p.suffix.lower() in (".pt", ".pth", ".ckpt", ".bin") or (
        p.is_file() and p.suffix.lower() not in (".yaml", ".yml")
    )


def load_predict_model(source: Any, config: Any = None) -> torch.nn.Module:
    """A UniQuery4R, a checkpoint path or a config name / YAML -> UniQuery4R (on the CPU).

    Checkpoints go through ``uq4r.factory.load_model`` (strict, weights-only); ``config``
    loads a checkpoint's weights into another config with the same strict check.
    """
    if isinstance(source, UniQuery4R):
        return source
    if is_checkpoint_path(source):
        return load_model(source, config=config)
    return create_model(source)


def _cpu_busy_fractions() -> tuple[float, float] | None:
    """(busy, idle) jiffies of all CPUs from /proc/stat, or None where it is unreadable."""
    try:
        vals = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)  # idle + iowait
    return float(sum(vals) - idle), float(idle)


def free_cpu_threads(sample_s: float = 0.2) -> int:
    """Torch threads for a CPU run: the cores this process may use (affinity) that are idle right now, at least 1.

    Two threads on two cores while another process keeps one busy stall at every parallel
    region (measured: a flow chunk 4.3 s instead of 0.3 s); one thread on the free core
    does not. Busy cores are read from /proc/stat over ``sample_s`` seconds.
    """
    try:
        allowed = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = os.cpu_count() or 1
    total = os.cpu_count() or allowed
    a = _cpu_busy_fractions()
    if a is None or sample_s <= 0:
        return max(1, allowed)
    time.sleep(sample_s)
    b = _cpu_busy_fractions()
    if b is None:  # /proc/stat vanished between the two reads
        return max(1, allowed)
    busy, idle = b[0] - a[0], b[1] - a[1]
    if busy + idle <= 0:
        return max(1, allowed)
    busy_cores = total * busy / (busy + idle)
    # a core counts as taken from ~half busy on: a thread sharing it runs at half speed and stalls the rest
    free = allowed - int(busy_cores + 0.5)
    return max(1, min(allowed, free))
