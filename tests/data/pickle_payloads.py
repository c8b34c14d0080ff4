"""Crafted pickle payloads for the "no data file can run code" tests of every reader."""

from __future__ import annotations

import builtins
import os
from pathlib import Path
from typing import Any


class FileCreator:
    """An object whose unpickling calls ``reduce`` (a callable and its arguments): it would create a file."""

    def __init__(self, reduce: tuple[Any, tuple[Any, ...]]) -> None:
        self.reduce = reduce

    def __reduce__(self):
        return self.reduce


def creates(marker: Path, how: str = "builtins.open") -> FileCreator:
    """A payload that creates ``marker`` when unpickled, through ``os.system`` or ``builtins.open``."""
    if how == "os.system":
        return FileCreator((os.system, (f"touch {marker}",)))
    return FileCreator((builtins.open, (str(marker), "w")))
