"""Training diagnostics reach the logs only on the steps that compute them (no stale repeats)."""

from __future__ import annotations

import csv

import pytest
from test_lit_train import _cfg

from uq4r.lit.train import fit

# trains for a few steps through Lightning
pytestmark = pytest.mark.slow


def _rows(run) -> list[dict[str, str]]:
    (path,) = sorted((run / "csv").glob("version_*/metrics.csv"))
    with open(path) as f:
        return list(csv.DictReader(f))


def test_grad_norms_are_logged_only_on_the_steps_that_compute_them(tmp_path):
    fit(_cfg("train.max_steps=5", "train.grad_norm_every=3", "train.checkpoint_every=5"), tmp_path, progress=False)
    rows = _rows(tmp_path)
    key = "train/diag/grad_norm/flow_direction"
    steps = sorted({int(r["step"]) for r in rows if r.get(key)})
    assert steps == [0, 3]  # Lightning's self.log would have repeated step 0's value at steps 1 and 2
    values = [float(r[key]) for r in rows if r.get(key)]
    assert len(values) == 2 and all(v > 0 for v in values) and values[0] != values[1]
    logged = {int(r["step"]) for r in rows if r.get("train/loss")}
    assert logged == {0, 1, 2, 3, 4}  # the loss itself is still logged every step (log_every=1)
    totals = sorted(int(r["step"]) for r in rows if r.get("diag/grad_norm_total"))
    assert totals == [0, 1, 2, 3, 4]  # computed every log_every (1) step, written once each
