"""What readers and fixture writers share: on-disk format constants, the "synthetic" root, the scan loop.

Readers import this small module instead of ``uq4r.data.format_writers`` (the fixture writer, which pulls
in the procedural generator); the format writers register themselves here for ``resolve_root``.
"""

from __future__ import annotations

import functools
import tempfile
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

import torch

__all__ = ["SINTEL_TAG", "P3D_FLIP", "register_synthetic_writer", "resolve_root", "scan_sequences"]

SINTEL_TAG = 202021.25  # first float of every Sintel .dpt / .cam file
P3D_FLIP = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))  # OpenCV <-> PyTorch3D camera axes

# format name -> fn(root) writing a tiny synthetic clip in that format; filled by uq4r.data.format_writers
_SYNTHETIC_WRITERS: dict[str, Callable[[Path], object]] = {}

T = TypeVar("T")
R = TypeVar("R")


def register_synthetic_writer(fmt: str, fn: Callable[[Path], object]) -> None:
    """``fn(root)`` writes a tiny synthetic clip in format ``fmt`` under ``root`` (for ``resolve_root``)."""
    _SYNTHETIC_WRITERS[fmt] = fn


def _writer_version(fn: Callable[[Path], object]) -> str:
    """A short hash of the source file that defines ``fn``: a cached clip from an older writer is not reused."""
    import hashlib
    import inspect

    while isinstance(fn, functools.partial):
        fn = fn.func
    try:
        src = Path(inspect.getsourcefile(fn) or "").read_bytes()
    except (OSError, TypeError):
        return "v1"
    return hashlib.sha1(src).hexdigest()[:10]


def resolve_root(root: str | Path, fmt: str) -> Path:
    """``root`` as a Path; the string "synthetic" exports a tiny clip in format ``fmt`` to a cache dir."""
    if str(root) != "synthetic":
        return Path(root)
    if fmt not in _SYNTHETIC_WRITERS:
        raise KeyError(
            f"no synthetic writer for format '{fmt}'; known: {sorted(_SYNTHETIC_WRITERS)} "
            "(uq4r.data.format_writers registers them when uq4r.data is imported)"
        )
    out = Path(tempfile.gettempdir()) / f"uq4r_synthetic_{fmt}_{_writer_version(_SYNTHETIC_WRITERS[fmt])}"
    if not (out / ".complete").exists():
        tmp = Path(tempfile.mkdtemp(prefix=f"uq4r_{fmt}_", dir=tempfile.gettempdir()))
        _SYNTHETIC_WRITERS[fmt](tmp)
        (tmp / ".complete").write_text("ok")
        try:
            tmp.rename(out)
        except OSError:  # another process won the race: use its copy
            pass
    return out


def scan_sequences(
    reader: str,
    candidates: Iterable[T],
    read: Callable[[T], R | None],
    strict: bool,
    empty: str,
    errors: tuple[type[BaseException], ...] = (KeyError, ValueError, OSError),
) -> list[R]:
    """``read`` every candidate; one that fails raises (``strict``) or is skipped with a warning naming it.

    ``read`` returns the sequence entry, or None for a candidate that is not a sequence at all (no
    warning). No readable sequence at all is a ValueError with the message ``empty``.
    """
    out: list[R] = []
    for cand in candidates:
        try:
            entry = read(cand)
        except errors as e:
            if strict:
                raise
            warnings.warn(f"{reader}: skipping {cand}: {e}", stacklevel=3)
            continue
        if entry is not None:
            out.append(entry)
    if not out:
        raise ValueError(empty)
    return out
