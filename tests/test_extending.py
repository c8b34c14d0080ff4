"""docs/extending.md, followed literally: write its files, run its commands and its Python blocks, in order.

Every fenced block tagged ``file=<name>`` is written to a fresh folder; then every ``bash``
block (each line a ``uq4r ...`` command) and every untagged ``python`` block runs there in page
order, in one child process (``uq4r.cli.main`` for the commands, so the page's registrations
stay out of this session and the interpreter starts once).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "extending.md"
BLOCK = re.compile(r"^```(\w+)(?: file=(\S+))?\n(.*?)^```$", re.S | re.M)

DRIVER = textwrap.dedent(
    """
    import json, shlex, sys, time
    from uq4r.cli import main
    t0 = time.perf_counter()
    for i, (lang, code) in enumerate(json.load(open("blocks.json"))):
        print(f"== {time.perf_counter() - t0:.1f} s", flush=True)
        if lang == "bash":
            for line in code.strip().splitlines():
                words = shlex.split(line)
                assert words[0] == "uq4r", line
                print(f"== block {i}: {line}", flush=True)
                rc = main(words[1:])
                assert rc == 0, f"block {i}: `{line}` exited with {rc}"
        else:
            print(f"== block {i}: python", flush=True)
            exec(compile(code, f"<docs/extending.md block {i}>", "exec"), {"__name__": "__main__"})
    print("== page done")
    """
)


def _blocks() -> list[tuple[str, str | None, str]]:
    return [(m.group(1), m.group(2), m.group(3)) for m in BLOCK.finditer(PAGE.read_text())]


def test_page_is_one_worked_example():
    """One plugin file with a head, a loss, a metric and a flow parameterization; the config uses each by name."""
    blocks = _blocks()
    files = {name: code for _, name, code in blocks if name}
    assert {"motion_plugin.py", "motion.yaml", "motion_sweep.yaml"} <= set(files)
    plugin = files["motion_plugin.py"]
    for deco in ("@HEADS.register", "@LOSSES.register", "@METRICS.register", "@FLOW_PARAMS.register"):
        assert plugin.count(deco) == 1, deco
    config = files["motion.yaml"]
    assert "imports: [motion_plugin]" in config
    assert "{name: motion_prob}" in config and "{name: motion_bce" in config and "{name: sph_logmag}" in config
    commands = [line for lang, _, code in blocks if lang == "bash" for line in code.strip().splitlines()]
    for step in ("--dry-run", "uq4r train", "uq4r eval", "uq4r sweep", "uq4r predict", "uq4r conformance"):
        assert any(step in c for c in commands), f"the page does not run {step}"


@pytest.mark.slow
def test_following_the_page_end_to_end(tmp_path):
    blocks = _blocks()
    for _, name, code in blocks:
        if name:
            (tmp_path / name).write_text(code)
    runnable = [(lang, code) for lang, name, code in blocks if not name and lang in ("bash", "python")]
    (tmp_path / "blocks.json").write_text(json.dumps(runnable))
    (tmp_path / "driver.py").write_text(DRIVER)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))  # the plugin is found beside the YAML
    done = subprocess.run(
        [sys.executable, "driver.py"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
    )
    log = done.stdout[-4000:] + done.stderr[-4000:]
    assert done.returncode == 0 and "== page done" in done.stdout, log
    out = done.stdout
    assert "motion_prob" in out and "BCE" in out  # uq4r list heads / describe motion_bce with --imports
    assert "heads match their declarations" in out and "motion (" in out  # the dry run's forward check
    assert "torch.Size([1, 4]) torch.Size([1, 4, 3])" in out
    result = json.loads((tmp_path / "runs" / "motion_eval" / "eval.json").read_text())["trained"]
    assert 0.0 <= result["motion_acc"] <= 1.0
    assert "motion_acc" in (tmp_path / "runs" / "motion_sweep" / "results.md").read_text()


@pytest.mark.slow
def test_a_head_that_breaks_its_declaration_fails_the_dry_run_naming_it(tmp_path):
    """The page's head with its squeeze removed returns (B, Q, 1): the dry run stops in one line naming the head."""
    files = {name: code for _, name, code in _blocks() if name}
    plugin = files["motion_plugin.py"].replace("self.mlp(x).squeeze(-1)", "self.mlp(x)")
    assert plugin != files["motion_plugin.py"]
    (tmp_path / "motion_plugin.py").write_text(plugin)
    (tmp_path / "motion.yaml").write_text(files["motion.yaml"])
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    done = subprocess.run(
        [sys.executable, "-m", "uq4r.cli", "train", "motion.yaml", "--dry-run"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 2, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "head 'motion'" in lines[0] and "(1, 64, 1)" in lines[0] and "declares (B, Q)" in lines[0]
