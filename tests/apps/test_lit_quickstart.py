import json

import pytest
from test_lit_train import TINY_QUICKSTART

from uq4r.apps.quickstart import METRIC_KEYS, run_quickstart

# trains on the clock for its budget
pytestmark = pytest.mark.slow


def test_quickstart_writes_metrics_table_and_pictures(tmp_path):
    res = run_quickstart(tmp_path, budget_minutes=0.15, overrides=TINY_QUICKSTART, eval_clips=1, progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert list(saved) == [
        "trained",
        "untrained",
        "zero_motion",
        "constant_depth",
        "static_camera",
        "constant_velocity",
        "pose_from_gt",
    ]
    for row in ("trained", "untrained"):
        for k in METRIC_KEYS:
            assert k in saved[row], (row, k)
    for k in ("dyn_point_apd", "dyn_point_epe", "flow_tau", "flow_epe", "flow_tau_t1", "flow_epe_t1"):
        assert k in saved["zero_motion"]
    assert res["trained"]["dyn_point_epe"] == saved["trained"]["dyn_point_epe"]
    assert (tmp_path / "eval.md").read_text().count("zero_motion") >= 1
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    pics = list((tmp_path / "pictures").rglob("*.png"))
    assert pics, "quickstart must draw pictures"
    assert (tmp_path / "comparison.png").is_file()  # prediction beside ground truth
    assert (tmp_path / "cameras.png").is_file()  # camera trajectories with the baseline rows
    assert 0 <= saved["constant_depth"]["depth_abs_rel"] and saved["constant_depth"]["depth_pearson"] == 0.0
    assert saved["zero_motion"]["flow_cos_t1"] == 0.0
