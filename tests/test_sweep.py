import csv
import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from test_lit_train import TINY as _TRAIN_TINY

from uq4r.checkpoint import read_checkpoint
from uq4r.lit.train import fit
from uq4r.sweep import (
    collect,
    expand,
    load_spec,
    main,
    metric_higher_is_better,
    prepare_runs,
    run_dir_for,
    validate,
    write_results,
)

TINY = _TRAIN_TINY + ["train.max_steps=4"]


def _spec(**kw):
    d = {
        "name": "t",
        "base": "uq4r_tiny",
        "overrides": TINY,
        "axes": {"flow": {"dir_mag": [], "cartesian": ["model.heads.flow.param.name=cartesian"]}},
        "seeds": [0],
        "eval": {"num_clips": 1, "num_views": 3, "height": 56, "width": 56, "num_tracks": 32, "max_targets": 3},
        "metrics": ["flow_tau", "flow_epe"],
    }
    d.update(kw)
    return d


def _write_spec(tmp_path, **kw):
    p = tmp_path / "spec.yaml"
    p.write_text(OmegaConf.to_yaml(OmegaConf.create(_spec(**kw))))
    return p


def test_grid_is_the_product_of_axes_then_explicit_variants():
    vs = expand(
        {"a": {"x": ["m.k=1"], "y": ["m.k=2"]}, "b": {"p": [], "q": ["n.j=3", "n.i=4"]}},
        [{"name": "extra", "label": "Extra row", "overrides": ["z=1"]}],
    )
    assert [v.name for v in vs] == ["x-p", "x-q", "y-p", "y-q", "extra"]
    assert vs[1].overrides == ("m.k=1", "n.j=3", "n.i=4")
    assert vs[-1].label == "Extra row" and vs[-1].overrides == ("z=1",)
    with pytest.raises(ValueError, match="unique"):
        expand({"a": {"x": []}}, [{"name": "x"}])
    with pytest.raises(ValueError, match="no variants"):
        expand({}, [])
    with pytest.raises(ValueError, match="folder-safe"):
        expand({"a": {"bad name/": []}})


def test_spec_seeds_labels_and_sweep_overrides(tmp_path):
    spec = load_spec(_write_spec(tmp_path, labels={"cartesian": "Cartesian"}), ["seeds=[1,2]", "eval.num_clips=2"])
    assert spec.seeds == [1, 2] and spec.eval["num_clips"] == 2
    assert [v.label for v in spec.variants] == ["dir_mag", "Cartesian"]
    cfgs = validate(spec)
    assert set(cfgs) == {("dir_mag", 1), ("dir_mag", 2), ("cartesian", 1), ("cartesian", 2)}
    assert cfgs[("cartesian", 2)].model.heads.flow.param.name == "cartesian" and cfgs[("cartesian", 2)].seed == 2
    assert cfgs[("dir_mag", 1)].model.heads.flow.param.name == "dir_mag"
    # CLI overrides come after the spec's: they win for every variant
    assert validate(spec, ["train.max_steps=9"])[("dir_mag", 1)].train.max_steps == 9
    with pytest.raises(KeyError, match="unknown sweep spec key"):
        load_spec(_write_spec(tmp_path), ["sede=[1]"])
    with pytest.raises(KeyError, match="unknown eval keys"):
        load_spec(_write_spec(tmp_path, eval={"num_clip": 1}))


@pytest.mark.parametrize(
    "bad,match",
    [
        ("loss.terms.point.name=pointt", "Unknown loss 'pointt'"),
        ("model.heads.flow.param.name=cartesain", "cartesian"),
        ("train.max_stpes=3", "max_stpes"),
        ("model.decoder.num_blcks=2", "num_blcks"),
    ],
)
def test_a_typo_in_one_variant_fails_the_whole_sweep_up_front(tmp_path, bad, match):
    spec_path = _write_spec(tmp_path, variants=[{"name": "typo", "overrides": [bad]}])
    with pytest.raises((KeyError, TypeError, ValueError), match=match) as err:
        validate(load_spec(spec_path))
    assert "typo" in str(err.value)
    out = tmp_path / "out"
    assert main([str(spec_path), "--out", str(out)]) == 2
    assert not out.exists()  # nothing was trained, not even the valid variants


def test_dry_run_prints_grid_and_runs_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(_write_spec(tmp_path)), "--out", str(out), "--dry-run", "train.max_steps=7"]) == 0
    text = capsys.readouterr().out
    assert "2 variants x 1 seeds" in text and "model.heads.flow.param.name=cartesian" in text and "max_steps 7" in text
    assert not out.exists()


def _fake_run(out, spec, variant, seed, metrics=None, error=None):
    d = run_dir_for(out, variant, seed)
    if metrics is not None:
        (d / "metrics.json").write_text(json.dumps({"steps": 10, "metrics": metrics}))
    if error is not None:
        (d / "status.json").write_text(json.dumps({"status": "failed", "error": error}))


def test_results_table_from_run_folders(tmp_path):
    spec = load_spec(_write_spec(tmp_path, seeds=[0, 1, 2]))
    out = tmp_path / "out"
    prepare_runs(spec, out, validate(spec))
    dm, ca = spec.variants
    for seed, (tau, ep) in enumerate([(0.5, 0.10), (0.7, 0.20), (0.6, 0.15)]):
        _fake_run(out, spec, dm, seed, {"flow_tau": tau, "flow_epe": ep})
    _fake_run(out, spec, ca, 0, {"flow_tau": 0.4, "flow_epe": 0.3})
    _fake_run(out, spec, ca, 1, error="RuntimeError: boom")
    md = write_results(out, spec)
    rows = [r for r in md.splitlines() if r.startswith("| ")]
    assert rows[0].startswith("| Variant | flow_tau ↑ | flow_epe ↓")
    # mean 0.6 and sample std 0.1 over three seeds, best in bold; one finished seed shows no +-
    assert "**0.6000 ± 0.1000**" in rows[1] and "**0.1500 ± 0.0500**" in rows[1] and "3/3" in rows[1]
    assert "| cartesian | 0.4000 | 0.3000 | 1/3 |" in rows[2]
    assert "seed 1: RuntimeError: boom" in md
    with open(out / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert table[0]["variant"] == "dir_mag" and math.isclose(float(table[0]["flow_tau_std"]), 0.1)
    assert table[1]["flow_tau_n"] == "1"
    assert (out / "results.png").stat().st_size > 1000
    statuses = {(r["variant"], r["seed"]): r["status"] for r in collect(out, spec)}
    assert statuses[("cartesian", 1)] == "failed" and statuses[("cartesian", 2)] == "pending"


def test_metric_directions():
    assert metric_higher_is_better("flow_tau") and metric_higher_is_better("dyn_point_apd")
    assert not metric_higher_is_better("flow_epe_t1") and not metric_higher_is_better("depth_abs_rel")
    assert metric_higher_is_better("auc@30") and not metric_higher_is_better("ate")
    assert not metric_higher_is_better("score", lower_is_better=["score"])
    # one table decides (uq4r.eval.directions), not substrings of the name: "flow_cos_t1" is up, "corr_px_median" down
    assert metric_higher_is_better("flow_cos_t1") and not metric_higher_is_better("corr_px_median")
    assert metric_higher_is_better("synthetic/depth_delta1")


def test_a_metric_without_a_direction_fails_when_the_spec_loads():
    with pytest.raises(KeyError, match="no declared direction"):
        load_spec(_spec(metrics=["flow_tau", "my_score"]))
    spec = load_spec(_spec(metrics=["my_score"], higher_is_better=["my_score"]))
    assert metric_higher_is_better("my_score", spec.lower_is_better, spec.higher_is_better)
    with pytest.raises(ValueError, match="both"):
        load_spec(_spec(lower_is_better=["flow_tau"], higher_is_better=["flow_tau"]))


def test_run_folder_refuses_a_changed_config(tmp_path):
    spec = load_spec(_write_spec(tmp_path))
    out = tmp_path / "out"
    prepare_runs(spec, out, validate(spec))
    with pytest.raises(ValueError, match="different config"):
        prepare_runs(spec, out, validate(spec, ["train.lr=0.1"]))


@pytest.mark.slow
def test_sweep_end_to_end_resumes_an_interrupted_run_and_isolates_a_failure(tmp_path, capsys):
    """Interrupted variant restarts from its checkpoint, finished ones are skipped, a failing one is recorded."""
    spec_path = _write_spec(tmp_path)
    spec = load_spec(spec_path)
    out = tmp_path / "out"
    cfgs = validate(spec)
    prepare_runs(spec, out, cfgs)
    dm, ca = spec.variants
    # dir_mag was killed mid-training: a checkpoint at step 2 of 4, no metrics
    part = OmegaConf.merge(cfgs[(dm.name, 0)], {"train": {"stop_at_step": 2}})
    fit(part, run_dir_for(out, dm, 0), progress=False)
    assert read_checkpoint(run_dir_for(out, dm, 0) / "checkpoints" / "last.ckpt")["global_step"] == 2
    # cartesian fails inside its worker: its checkpoint is garbage
    bad_ckpt = run_dir_for(out, ca, 0) / "checkpoints" / "last.ckpt"
    bad_ckpt.parent.mkdir(parents=True)
    bad_ckpt.write_bytes(b"not a checkpoint")

    assert main([str(spec_path), "--out", str(out)]) == 1  # one run failed
    m = json.loads((run_dir_for(out, dm, 0) / "metrics.json").read_text())
    assert m["resumed_from_step"] == 2 and m["steps"] == 4
    assert set(m["metrics"]) >= {"flow_tau", "flow_epe", "dyn_point_apd"}
    assert (run_dir_for(out, dm, 0) / "config.yaml").is_file() and (run_dir_for(out, dm, 0) / "log.txt").is_file()
    err = (run_dir_for(out, ca, 0) / "error.txt").read_text()
    assert "Error" in err and "Traceback" in err
    assert json.loads((run_dir_for(out, ca, 0) / "status.json").read_text())["status"] == "failed"
    md = (out / "results.md").read_text()
    assert "| dir_mag |" in md and "1/1" in md and "Failed runs" in md

    # re-running the same command: the finished run is skipped, the failed one retried (and fixed)
    bad_ckpt.unlink()
    before = (run_dir_for(out, dm, 0) / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main([str(spec_path), "--out", str(out)]) == 0
    assert "1 finished run(s) skipped; 1 to run" in capsys.readouterr().out
    assert (run_dir_for(out, dm, 0) / "metrics.json").stat().st_mtime_ns == before
    assert not (run_dir_for(out, ca, 0) / "error.txt").exists()
    assert "Failed runs" not in (out / "results.md").read_text()


def test_slurm_executor_through_submitit_local(tmp_path):
    pytest.importorskip("submitit")
    spec_path = _write_spec(
        tmp_path, axes={"flow": {"dir_mag": []}}, slurm={"nodes": 1, "gpus_per_node": 0, "timeout_min": 10}
    )
    out = tmp_path / "out"
    code = main(
        [str(spec_path), "--out", str(out), "--executor", "slurm", "--submitit-cluster", "local", "train.max_steps=2"]
    )
    assert code == 0
    m = json.loads((out / "runs" / "dir_mag" / "seed_0" / "metrics.json").read_text())
    assert m["steps"] == 2 and math.isfinite(m["metrics"]["flow_epe"])
    assert any((out / "submitit").iterdir())  # submitit's own job folder (pickles, logs)
    assert "| dir_mag |" in (out / "results.md").read_text()


def test_shipped_specs_validate():
    shipped = ("flow_param", "supervised_tasks", "pyramid_blocks", "small_scale_recipe", "small_scale_extras")
    for name in (*shipped, "depth_images", "dense_depth_weight", "correspondence", "learning_rate", "match_window"):
        spec = load_spec(name)
        cfgs = validate(spec)
        assert len(cfgs) == len(spec.variants) * len(spec.seeds) >= 4
        assert all(c.train.max_steps > 0 for c in cfgs.values())
    fp = load_spec("flow_param")
    names = {v.name: v for v in fp.variants}
    assert set(names) == {"cartesian", "dir_mag"} and len(fp.seeds) >= 3
    assert validate(fp)[("cartesian", fp.seeds[0])].model.heads.flow.param.name == "cartesian"
    torch.manual_seed(0)


@pytest.mark.slow
def test_a_sweep_killed_mid_training_restarts_from_the_checkpoint(tmp_path):
    """SIGTERM the driver while a run trains: the run stops; the same command resumes it from last.ckpt."""
    import os
    import signal
    import subprocess
    import sys
    import time

    spec_path = _write_spec(tmp_path, axes={"flow": {"dir_mag": []}}, overrides=TINY + ["train.max_steps=24"])
    out = tmp_path / "out"
    ckpt = out / "runs" / "dir_mag" / "seed_0" / "checkpoints" / "last.ckpt"
    driver = subprocess.Popen(
        [sys.executable, "-m", "uq4r.sweep", str(spec_path), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 240
        while not ckpt.is_file() and time.time() < deadline and driver.poll() is None:
            time.sleep(0.2)
        assert ckpt.is_file(), "no checkpoint appeared"
        time.sleep(0.5)  # let the atomic rename settle; later saves keep it whole
        driver.send_signal(signal.SIGTERM)
        assert driver.wait(timeout=60) != 0
    finally:
        if driver.poll() is None:
            driver.kill()
    assert not (out / "runs" / "dir_mag" / "seed_0" / "metrics.json").exists()
    step = read_checkpoint(ckpt)["global_step"]
    assert 2 <= step < 24
    assert main([str(spec_path), "--out", str(out)]) == 0
    m = json.loads((out / "runs" / "dir_mag" / "seed_0" / "metrics.json").read_text())
    assert m["resumed_from_step"] >= step and m["steps"] == 24
    assert not [p for p in os.listdir(ckpt.parent) if p.endswith(".tmp")]
