"""docs/extending.md, followed literally: write its files, run its command and its check.

Every fenced block tagged ``file=<name>`` is written to a fresh folder; the YAML lines shown
for each component must appear in the experiment config the page trains; the ``bash`` block
runs (``uq4r`` as ``python -m uq4r.cli``, in a subprocess so the page's registrations stay
out of this session) and the untagged ``python`` block runs as a script afterwards.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "extending.md"
BLOCK = re.compile(r"^```(\w+)(?: file=(\S+))?\n(.*?)^```$", re.S | re.M)


def _blocks() -> list[tuple[str, str | None, str]]:
    return [(m.group(1), m.group(2), m.group(3)) for m in BLOCK.finditer(PAGE.read_text())]


def _run(argv: list[str], cwd: Path, env_extra: dict[str, str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    # the page's PYTHONPATH entries are relative to its folder; the package under test comes after them
    paths = [str((cwd / p).resolve()) for p in env_extra.pop("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(paths + [str(REPO)])
    env.update(env_extra)
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_page_shows_one_file_and_one_yaml_line_per_component():
    blocks = _blocks()
    files = {name: code for _, name, code in blocks if name}
    assert set(files) == {"my_heads.py", "my_flow.py", "my_losses.py", "my_data.py", "my_experiment.yaml"}
    lines = [code.strip() for lang, name, code in blocks if lang == "yaml" and not name]
    assert len(lines) == 4 and all("\n" not in line for line in lines)  # one YAML line each
    experiment = files["my_experiment.yaml"]
    for line in lines:
        assert line in experiment, f"the experiment config does not use the line the page shows: {line}"
    for module in ("my_heads", "my_flow", "my_losses", "my_data"):
        assert module in experiment.split("imports:")[1].splitlines()[0]


@pytest.mark.slow
def test_following_the_page_trains_and_queries(tmp_path):
    blocks = _blocks()
    for _, name, code in blocks:
        if name:
            (tmp_path / name).write_text(code)
    commands = [code.strip() for lang, name, code in blocks if lang == "bash"]
    scripts = [code for lang, name, code in blocks if lang == "python" and not name]
    assert len(commands) == 1 and len(scripts) == 1
    words = shlex.split(commands[0])
    env = {}
    while "=" in words[0]:  # leading VAR=value assignments
        k, v = words.pop(0).split("=", 1)
        env[k] = v
    assert words[0] == "uq4r"
    done = _run([sys.executable, "-m", "uq4r.cli", *words[1:]], tmp_path, dict(env))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    # the page's check, then (in the same interpreter, to save a start-up) the conformance
    # suite's checks on the page's components
    conformance = (
        "import torch\n"
        "import my_heads, my_flow, my_losses, my_data\n"
        "from uq4r.contracts import shape_matches\n"
        "from uq4r.data.sample import validate_sample\n"
        "from uq4r.registry import HEADS, FLOW_PARAMS, DATASETS, LOSSES\n"
        "h = HEADS.build(HEADS.test_config('normal')); o = h(*h.example_inputs())\n"
        "assert set(o) == set(h.provides()) and all(shape_matches(s, o[k].shape) for k, s in h.provides().items())\n"
        "p = FLOW_PARAMS.build('bounded'); r = p(*p.example_inputs())\n"
        "assert set(r) == set(p.provides()) and p.example_inputs()[0].shape[-1] == p.num_channels\n"
        "validate_sample(DATASETS.build(DATASETS.test_config('synthetic_subset'))[1])\n"
        "assert [q.key for q in LOSSES.build('normal_facing').requirements()] == ['normal']\n"
        "print('conformant')\n"
    )
    (tmp_path / "check.py").write_text(scripts[0] + "\n" + conformance)
    done = _run([sys.executable, "check.py"], tmp_path, dict(env))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "torch.Size([1, 4, 3]) torch.Size([1, 4, 3])" in done.stdout and "conformant" in done.stdout
