"""METRICS: every reported key declares its direction there, and plugin metrics are computed per clip by evaluation."""

from __future__ import annotations

import pytest
import torch

from uq4r.eval.directions import (
    BuiltinMetric,
    Metric,
    builtin_metric_names,
    format_registered_table,
    higher_is_better,
    plugin_metric_names,
    registered_metrics,
)
from uq4r.model import QueryOutput
from uq4r.registry import METRICS


@pytest.fixture
def hit_rate(monkeypatch):
    """A plugin metric registered for one test: share of valid tracks whose 'score' output exceeds 0."""
    entries = dict(METRICS._entries)
    monkeypatch.setattr(METRICS, "_entries", entries)

    @METRICS.register("test_hit_rate")
    class HitRate(Metric):
        """Share of valid (t, track) entries whose score > 0."""

        higher_is_better = True
        requires = ("score",)

        def compute(self, outputs, clip):
            valid = clip["track_valid"].bool()
            return float((outputs["score"] > 0)[valid].float().mean())

    return "test_hit_rate"


# what each reported number means, written out here independently of uq4r.eval.directions
UP = ("dyn_point_apd", "point_apd", "flow_tau", "flow_tau_t1", "auc@5", "auc@30", "depth_delta1", "depth_pearson")
UP += ("flow_cos_t1", "flow_cos_t1_lateral", "flow_axial_r_t1")
DOWN = ("dyn_point_epe", "point_epe", "point_epe_unaligned", "flow_epe", "flow_epe_unaligned", "flow_epe_t1")
DOWN += ("flow_epe_t1_unaligned", "ate", "rpe_trans", "rpe_rot", "depth_abs_rel", "corr_px_median")


def test_every_builtin_key_is_a_registered_metric_class_carrying_its_direction():
    assert set(builtin_metric_names()) == set(UP) | set(DOWN)
    for key in UP + DOWN:
        cls = METRICS.get(key)
        assert isinstance(cls, type) and issubclass(cls, BuiltinMetric), key
        assert "higher_is_better" in vars(cls) and cls.higher_is_better is (key in UP), key  # on the class itself
        assert higher_is_better(key) is (key in UP)
    import uq4r.eval.directions as D

    tables = [n for n, v in vars(D).items() if isinstance(v, dict) and n.isupper()]
    assert not tables, f"directions.py keeps a side table {tables}: the direction lives on the classes"
    assert higher_is_better("synthetic/flow_tau") and not higher_is_better("kubric/ate")
    assert higher_is_better("auc@30|dolly")  # a per-motion group takes its key's direction
    assert not higher_is_better("synthetic/rpe_rot|orbit")
    with pytest.raises(KeyError, match="no declared direction"):
        higher_is_better("flow_taus")
    assert not set(plugin_metric_names()) & set(UP + DOWN)  # built-ins are not recomputed


def test_a_plugin_metric_declares_its_direction_and_is_computed_on_the_tracks(hit_rate):
    assert higher_is_better(f"synthetic/{hit_rate}") and hit_rate in plugin_metric_names()
    T, N = 3, 4
    # one query per (target frame t, track), target-frame major, as frame0_track_queries lays them out
    score = torch.tensor([[1.0, -1.0, 2.0, -3.0], [1.0, 1.0, -1.0, -1.0], [-1.0, -1.0, -1.0, 5.0]])
    valid = torch.ones(T, N, dtype=torch.bool)
    valid[2, 3] = False  # the only positive score at t = 2 is on an invalid entry
    clip = {"trajectories": torch.zeros(T, N, 3), "track_valid": valid}
    out = QueryOutput.from_dict({"score": score.reshape(1, T * N)})
    got = registered_metrics(out, clip, T, "clip 0")
    assert got == {hit_rate: pytest.approx(4 / 11)}  # positives at valid entries: 2 + 2 + 0 out of 11
    # a model without the output leaves the key out (no NaN); a clip without tracks too
    assert registered_metrics(QueryOutput.from_dict({"other": score.reshape(1, -1)}), clip, T, "c") == {}
    assert registered_metrics(out, {"images": torch.zeros(1)}, T, "c") == {}


def test_the_registered_table_lists_plugin_metrics_per_dataset(hit_rate):
    results = {"trained": {f"synthetic/{hit_rate}": 0.5, hit_rate: 0.5}, "zero_motion": {"flow_epe": 1.0}}
    md = format_registered_table(results)
    assert f"{hit_rate} ↑" in md and "| trained | 0.5 | 0.5 |" in md and "| zero_motion | - | - |" in md
    assert format_registered_table({"trained": {"flow_epe": 1.0}}) == ""
