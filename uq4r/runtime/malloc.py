"""Process-wide glibc malloc settings for fast CPU decoding (opt-in; a no-op elsewhere).

glibc serves every allocation above its mmap threshold (128 KiB, adapting up to the size
of the last freed block) with a fresh ``mmap`` and returns it to the kernel on free, so a
decode that allocates the same multi-MB activations for every tile page-faults them all in
again each time (~8k minor faults per 30k-query call of ``uq4r_tiny``). Raising the mmap
and trim thresholds keeps freed memory in the heap for reuse, as jemalloc/tcmalloc would.
The settings are process-wide, so only entry points call this (benchmarks, ``uq4r predict``
on CPU), never library code on import; ``UQ4R_MALLOC=default`` switches it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["tune_cpu_malloc", "tuned_settings"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_applied: dict[str, int] | None = None


def tune_cpu_malloc(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> dict[str, int] | None:
    """Raise glibc's mmap/trim thresholds (bytes) -> the values set, or None where not applied.

    ``mmap_threshold`` is capped by glibc at 32 MiB on 64-bit systems. Returns None on
    non-glibc platforms, when ``UQ4R_MALLOC=default`` is set, or when glibc refuses a value.
    """
    global _applied
    if _applied is not None:
        return dict(_applied)
    if os.environ.get("UQ4R_MALLOC", "").lower() == "default" or not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    if not (mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) and mallopt(_M_TRIM_THRESHOLD, int(trim_threshold))):
        return None
    _applied = {"mmap_threshold": int(mmap_threshold), "trim_threshold": int(trim_threshold)}
    return dict(_applied)


def tuned_settings() -> dict[str, int] | None:
    """The thresholds ``tune_cpu_malloc`` set in this process, or None if it has not applied any."""
    return None if _applied is None else dict(_applied)
