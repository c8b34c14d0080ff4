"""``uq4r <cmd> --help`` stays light: the imports kept inside functions for it keep doing their job."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# each case starts a fresh Python that imports torch
pytestmark = pytest.mark.slow

# run as the console script does (argv[0] "uq4r": no component registration at import)
PROBE = """
import json, sys
sys.argv = ["uq4r"]
from uq4r.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
print(json.dumps({{m: m in sys.modules for m in {mods!r}}}))
"""


def _loaded(argv: list[str], mods: list[str]) -> dict[str, bool]:
    """Which of ``mods`` a fresh ``uq4r`` process has imported after ``argv``."""
    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(argv=argv, mods=mods)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("cmd", ["sweep", "compare", "view", "predict"])
def test_help_loads_neither_lightning_nor_matplotlib(cmd: str) -> None:
    """Lightning and matplotlib (seconds each) load only where a command trains, validates or draws a chart."""
    loaded = _loaded([cmd, "--help"], ["lightning", "lightning.pytorch", "matplotlib", "uq4r.lit"])
    assert not any(loaded.values()), f"uq4r {cmd} --help imported {[m for m, v in loaded.items() if v]}"
