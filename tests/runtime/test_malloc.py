"""uq4r.runtime.malloc: glibc thresholds are applied once, or the function says it did nothing."""

from __future__ import annotations

import subprocess
import sys

import pytest

# each test starts a fresh Python that imports torch
pytestmark = pytest.mark.slow

CODE = "import uq4r.runtime.malloc as m; a = m.tune_cpu_malloc(); b = m.tune_cpu_malloc(); print(a == b == m.tuned_settings(), a)"


def _run(env_extra: dict[str, str]) -> str:
    import os

    env = {**os.environ, **env_extra}
    return subprocess.run(
        [sys.executable, "-c", CODE], capture_output=True, text=True, env=env, check=True
    ).stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_tune_cpu_malloc_applies_once_in_a_fresh_process():
    out = _run({"UQ4R_MALLOC": ""})
    assert out.startswith("True {'mmap_threshold': 33554432, 'trim_threshold': 1073741824}"), out


def test_tune_cpu_malloc_can_be_switched_off():
    assert _run({"UQ4R_MALLOC": "default"}) == "True None"
