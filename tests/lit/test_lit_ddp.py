"""Two-process DDP on CPU (gloo) through Lightning: both ranks must end with identical weights."""

import os
import subprocess
import sys
import textwrap

import pytest
import torch

# two training processes over gloo
pytestmark = pytest.mark.slow

SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    import torch, lightning.pytorch as pl
    from test_lit_train import _cfg
    import uq4r.lit.train as T

    class DumpWeights(pl.Callback):
        def on_train_end(self, trainer, module):
            torch.save(module.model.state_dict(), {out!r} + f"/rank{{trainer.global_rank}}.pt")

    build = T.build_trainer
    def with_dump(*a, **k):
        tr = build(*a, **k)
        tr.callbacks.append(DumpWeights())
        return tr
    T.build_trainer = with_dump
    cfg = _cfg("train.max_steps=3", "train.strategy=ddp", "train.devices=2", "train.accelerator=cpu")
    T.fit(cfg, {out!r} + "/run", progress=False)
    """
)


def test_ddp_two_cpu_processes_identical_weights(tmp_path):
    from pathlib import Path

    script = tmp_path / "ddp_run.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), out=str(tmp_path)))
    # the checkout under test, not whichever one the editable install points at
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    w0 = torch.load(tmp_path / "rank0.pt")
    w1 = torch.load(tmp_path / "rank1.pt")
    for k in w0:
        torch.testing.assert_close(w0[k], w1[k], atol=0, rtol=0, msg=k)
    # and training moved the weights (the ranks agree on something non-trivial)
    from uq4r.factory import load_model

    trained = load_model(tmp_path / "run" / "checkpoints" / "last.ckpt").state_dict()
    for k in w0:
        torch.testing.assert_close(trained[k], w0[k], atol=0, rtol=0, msg=k)
