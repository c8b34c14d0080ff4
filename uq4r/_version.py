"""The package version, in a module of its own so that any module can read it without the front door."""

from __future__ import annotations

__version__ = "0.1.0"
