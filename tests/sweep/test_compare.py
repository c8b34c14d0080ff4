import csv
import io
import json
import math

import pytest

from uq4r.errors import UserError
from uq4r.sweep.compare import compare, load_columns, main, to_csv, to_markdown

T975_2 = 4.302652729911275  # Student t, 0.975 quantile, 2 degrees of freedom


def _run(d, cfg, metrics, commit="a" * 40, layout="sweep", steps=10):
    d.mkdir(parents=True)
    rec = {
        "kind": "train",
        "git": {"commit": commit, "dirty": False, "diff_sha256": None},
        "versions": {"uq4r": "0.1.0", "torch": "2.x"},
        "machine": {"cpu": "AMD EPYC", "threads": 1},
        "precision": "32",
        "config": cfg,
        "config_hash": str(hash(json.dumps(cfg, sort_keys=True))),
    }
    (d / "run.json").write_text(json.dumps(rec))
    if layout == "sweep":
        (d / "metrics.json").write_text(json.dumps({"steps": steps, "metrics": metrics}))
    elif layout == "quickstart":
        (d / "metrics.json").write_text(json.dumps({"trained": metrics, "untrained": {"flow_tau": -1.0}}))
    else:
        (d / "eval.json").write_text(json.dumps({"trained": metrics}))


def test_two_runs_side_by_side(tmp_path, capsys):
    a_cfg = {"seed": 1, "train": {"lr": 0.001, "max_steps": 400}, "model": {"dim": 64}}
    b_cfg = {"seed": 1, "train": {"lr": 0.002, "max_steps": 400}, "model": {"dim": 64, "extra": True}}
    _run(tmp_path / "a", a_cfg, {"flow_tau": 10.0, "flow_epe": 0.30, "plugin_score": 1.0}, layout="quickstart")
    _run(tmp_path / "b", b_cfg, {"flow_tau": 12.5, "flow_epe": 0.25}, commit="b" * 40, layout="eval")
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--csv", str(tmp_path / "c.csv")]) == 0
    md = capsys.readouterr().out
    assert "| `train.lr` | 0.0010 | 0.0020 |" in md and "| `model.extra` | <absent> | True |" in md
    assert "max_steps" not in md  # equal keys are not differences
    assert "| commit | aaaaaaaaaa | bbbbbbbbbb |" in md
    assert "| flow_tau ↑ | 10.00 | 12.50; Δ +2.50 |" in md and "| flow_epe ↓ | 0.3000 | 0.2500; Δ -0.0500 |" in md
    assert "plugin_score" in md  # a metric only one run reports, with no declared direction
    rows = list(csv.reader(io.StringIO((tmp_path / "c.csv").read_text())))
    assert rows[0][:4] == ["section", "key", "a", "b"]
    tau = next(r for r in rows if r[:2] == ["metric", "flow_tau"])
    assert math.isclose(float(tau[4]), 2.5)


def test_a_sweep_folder_gives_paired_intervals_per_variant(tmp_path):
    sweep = tmp_path / "sweep"
    ref_tau, var_tau = [0.50, 0.60, 0.70], [0.60, 0.72, 0.79]
    for i, seed in enumerate((0, 10, 20)):
        base = {"seed": seed, "model": {"flow": "dir_mag"}}
        _run(sweep / "runs" / "dir_mag" / f"seed_{seed}", base, {"flow_tau": ref_tau[i]})
        _run(
            sweep / "runs" / "cartesian" / f"seed_{seed}",
            {**base, "model": {"flow": "cartesian"}},
            {"flow_tau": var_tau[i]},
        )
    cols = load_columns([sweep])
    assert [c.name for c in cols] == ["cartesian", "dir_mag"]
    res = compare(cols)
    assert res["config"] == [("model.flow", ["cartesian", "dir_mag"])]  # the seed is not a variant difference
    ((key, means, diffs),) = res["metrics"]
    d = [r - v for r, v in zip(ref_tau, var_tau)]  # dir_mag - cartesian (the first column is the reference)
    mu = sum(d) / 3
    half = T975_2 * math.sqrt(sum((x - mu) ** 2 for x in d) / 2) / math.sqrt(3)
    assert math.isclose(diffs[0].mean, mu) and math.isclose(diffs[0].lo, mu - half, rel_tol=1e-9)
    assert diffs[0].separated and f"**Δ {mu:+.4f} [{mu - half:+.4f}, {mu + half:+.4f}] (3 seeds)**" in to_markdown(
        cols, res
    )
    assert len(load_columns([sweep], per_run=True)) == 6
    assert "metric,flow_tau" in to_csv(cols, res)


def test_errors_and_help(tmp_path, capsys):
    with pytest.raises(UserError, match="holds no run.json"):
        load_columns([tmp_path])
    _run(tmp_path / "only", {"seed": 1}, {"flow_tau": 1.0})
    with pytest.raises(UserError, match="at least two"):
        load_columns([tmp_path / "only"])
    with pytest.raises(UserError, match="not a folder"):
        load_columns([tmp_path / "missing", tmp_path])
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "RUN_OR_SWEEP" not in capsys.readouterr().err
    from uq4r.cli import SUBCOMMANDS

    assert SUBCOMMANDS["compare"][0] == "uq4r.sweep.compare:main"
