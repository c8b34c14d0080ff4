"""Shared test fixtures: the ``../shared`` folder (override with UQ4R_SHARED)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def shared_path() -> Path:
    """The shared data folder: $UQ4R_SHARED, else ../shared beside the repository."""
    return Path(os.environ.get("UQ4R_SHARED", REPO.parent / "shared")).resolve()


def pytest_addoption(parser: pytest.Parser) -> None:
    """``--uq4r-plugin MOD``: import a plugin module first, so tests/test_conformance.py holds its components too."""
    parser.addoption(
        "--uq4r-plugin",
        action="append",
        default=[],
        metavar="MOD",
        help="plugin module to import before collection (repeatable; searched in the current folder and PYTHONPATH)",
    )


def pytest_configure(config: pytest.Config) -> None:
    """Share the cores among xdist workers; import the ``--uq4r-plugin`` modules before the registries are listed."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers > 1 and "OMP_NUM_THREADS" not in os.environ:
        # each worker's torch would otherwise start one thread per core: n workers oversubscribe the cores n times,
        # and the subprocesses that tests start inherit the same count
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n = max(1, cores // workers)
        os.environ["OMP_NUM_THREADS"] = str(n)
        torch.set_num_threads(n)
    mods = [m.strip() for item in config.getoption("--uq4r-plugin") for m in item.split(",") if m.strip()]
    if mods:
        from uq4r.registry import import_modules

        import_modules(mods, search=[os.getcwd()], source="--uq4r-plugin")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """Path of ../shared; skips the test with a clear reason when it is absent."""
    p = shared_path()
    if not p.is_dir():
        pytest.skip(f"shared data folder not found at {p} (set UQ4R_SHARED to its location)")
    return p


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    yield
