import csv
import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from test_lit_train import TINY as _TRAIN_TINY

from uq4r.io.checkpoint import read_checkpoint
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


@pytest.mark.slow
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


T975 = {1: 12.706204736174698, 2: 4.302652729911275, 9: 2.2621571627409915}  # Student t 0.975 quantiles


def test_results_table_from_run_folders(tmp_path):
    spec = load_spec(_write_spec(tmp_path, seeds=[0, 1, 2], reference="dir_mag"))
    out = tmp_path / "out"
    prepare_runs(spec, out, validate(spec))
    dm, ca = spec.variants
    for seed, (tau, ep) in enumerate([(0.5, 0.10), (0.7, 0.20), (0.6, 0.15)]):
        _fake_run(out, spec, dm, seed, {"flow_tau": tau, "flow_epe": ep, "my_plugin_score": 1.0 + seed})
    _fake_run(out, spec, ca, 0, {"flow_tau": 0.4, "flow_epe": 0.3})
    _fake_run(out, spec, ca, 1, error="RuntimeError: boom")
    md = write_results(out, spec)
    rows = [r for r in md.splitlines() if r.startswith("| ")]
    assert rows[0].startswith("| Variant | flow_tau ↑ | flow_epe ↓")
    assert "10 optimizer steps per run" in md and "paired t interval" in md
    # mean 0.6 and sample std 0.1 over three seeds; the reference is not bold (nothing to separate it from)
    assert "| dir_mag | 0.6000 ± 0.1000 (ref.) | 0.1500 ± 0.0500 (ref.) | 3/3 | 10 |" in rows[1]
    # one matched seed: the difference, no interval
    assert "0.4000; Δ -0.1000 (1 seed, no interval)" in rows[2] and "1/3" in rows[2]
    assert "seed 1: RuntimeError: boom" in md
    assert "my_plugin_score" in md  # a metric no table declares still shows (no arrow)
    with open(out / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert table[0]["variant"] == "dir_mag" and math.isclose(float(table[0]["flow_tau_std"]), 0.1)
    assert table[1]["flow_tau_n"] == "1" and math.isclose(float(table[1]["flow_tau_delta"]), -0.1)
    assert "my_plugin_score_mean" in table[0]
    assert (out / "results.png").stat().st_size > 1000
    statuses = {(r["variant"], r["seed"]): r["status"] for r in collect(out, spec)}
    assert statuses[("cartesian", 1)] == "failed" and statuses[("cartesian", 2)] == "pending"


def test_paired_intervals_bold_only_what_is_separated(tmp_path):
    """Hand-computed paired t intervals over matched seeds; a truncated run is listed, not averaged."""
    spec = load_spec(_write_spec(tmp_path, seeds=[0, 1, 2], reference="dir_mag"))
    out = tmp_path / "out"
    prepare_runs(spec, out, validate(spec))
    dm, ca = spec.variants
    ref_tau, var_tau = [0.50, 0.60, 0.70], [0.60, 0.72, 0.79]  # d = 0.10, 0.12, 0.09: separated
    ref_epe, var_epe = [0.10, 0.20, 0.15], [0.20, 0.18, 0.21]  # d = 0.10, -0.02, 0.06: not separated
    for s in range(3):
        _fake_run(out, spec, dm, s, {"flow_tau": ref_tau[s], "flow_epe": ref_epe[s]})
        _fake_run(out, spec, ca, s, {"flow_tau": var_tau[s], "flow_epe": var_epe[s]})
    md = write_results(out, spec)
    d = [0.10, 0.12, 0.09]
    mu = sum(d) / 3
    sd = math.sqrt(sum((x - mu) ** 2 for x in d) / 2)
    half = T975[2] * sd / math.sqrt(3)
    assert f"**Δ {mu:+.4f} [{mu - half:+.4f}, {mu + half:+.4f}]**" in md
    e = [0.10, -0.02, 0.06]
    me = sum(e) / 3
    se = math.sqrt(sum((x - me) ** 2 for x in e) / 2)
    he = T975[2] * se / math.sqrt(3)
    assert f"Δ {me:+.4f} [{me - he:+.4f}, {me + he:+.4f}] n.s." in md
    # seeds needed for flow_epe: smallest n with t_{n-1} * sd / sqrt(n) < |mean| (t from scipy, checked in
    # test_stats_quantiles_match_tables), found here by brute force
    from scipy.stats import t as student_t

    need = next(n for n in range(2, 100000) if student_t.ppf(0.975, n - 1) * se / math.sqrt(n) < abs(me))
    assert f"flow_epe {need}" in md and "Seeds needed to separate" in md
    # a truncated run (cap hit) leaves the mean and the pairing: the reference loses seed 2
    m = json.loads((run_dir_for(out, dm, 2) / "metrics.json").read_text())
    m.update(truncated=True, steps=7, max_steps=10)
    (run_dir_for(out, dm, 2) / "metrics.json").write_text(json.dumps(m))
    md = write_results(out, spec)
    assert "seed 2 truncated at 7" in md and "| dir_mag | 0.5500 ± 0.0707 (ref.)" in md
    d2 = [0.10, 0.12]
    m2, s2 = sum(d2) / 2, math.sqrt(sum((x - 0.11) ** 2 for x in d2))
    h2 = T975[1] * s2 / math.sqrt(2)
    assert f"Δ {m2:+.4f} [{m2 - h2:+.4f}, {m2 + h2:+.4f}]" in md


def test_stats_quantiles_match_tables():
    from uq4r.sweep.stats import paired_difference, seeds_to_separate, t_quantile, t_quantile_own

    for df, q in T975.items():
        assert math.isclose(t_quantile_own(0.975, df), q, rel_tol=1e-9)
        assert math.isclose(t_quantile(0.975, df), q, rel_tol=1e-9)
    assert math.isclose(t_quantile_own(0.025, 2), -T975[2], rel_tol=1e-9)
    # mean 1, sd 1: t_{5}/sqrt(6) = 1.049 > 1 but t_{6}/sqrt(7) = 0.925 < 1 -> 7 seeds
    assert seeds_to_separate(1.0, 1.0) == 7 and seeds_to_separate(0.0, 1.0) is None
    b = paired_difference([1.0, 2.0], [1.0, 1.0], method="bootstrap")  # d = 0, 1: resampled means 0, 0.5, 1
    assert (b.lo, b.hi, b.mean) == (0.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="same seed|values"):
        paired_difference([1.0], [1.0, 2.0])


def test_unequal_steps_between_variants_fail_validation(tmp_path):
    spec = load_spec(_write_spec(tmp_path, variants=[{"name": "longer", "overrides": ["train.max_steps=9"]}]))
    with pytest.raises(ValueError, match="different train.max_steps"):
        validate(spec)
    spec = load_spec(_write_spec(tmp_path, steps=6))
    assert {c.train.max_steps for c in validate(spec).values()} == {6}
    with pytest.raises(KeyError, match="reference"):
        load_spec(_write_spec(tmp_path, reference="nope"))


@pytest.mark.slow
def test_budget_measures_steps_once_on_the_reference(tmp_path, monkeypatch, capsys):
    import uq4r.apps.quickstart as qs

    calls = []

    def fake_probe(cfg, probe_steps=4):
        calls.append(cfg.model.heads.flow.param.name)
        return 2.5

    monkeypatch.setattr(qs, "probe_step_seconds", fake_probe)
    spec_path = _write_spec(tmp_path, reference="cartesian")
    out = tmp_path / "out"
    assert main([str(spec_path), "--out", str(out), "--budget-minutes", "0.5", "--dry-run"]) == 0
    text = capsys.readouterr().out
    # 0.5 min / 2.5 s per step = 12 steps for every variant, probed on the reference; the cap is twice the budget
    assert calls == ["cartesian"] and "12 steps for every variant" in text and "cap 1.0 min" in text
    assert "max_steps 12" in text and not out.exists()
    # a measurement stored in the folder (same budget, reference and config) is reused, not probed again
    from uq4r.io.provenance import config_hash

    ref_cfg = validate(load_spec(spec_path))[("cartesian", 0)]
    key = {"budget_minutes": 0.5, "reference": "cartesian", "config_hash": config_hash(ref_cfg)}
    out.mkdir()
    (out / "steps.json").write_text(json.dumps({**key, "steps": 7, "seconds_per_step": 4.0}))
    assert main([str(spec_path), "--out", str(out), "--budget-minutes", "0.5", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert calls == ["cartesian"] and "7 steps for every variant" in text and "stored in" in text
    assert main([str(spec_path), "--budget-minutes", "0"]) == 2


def test_resume_skips_only_runs_of_the_same_commit_and_config(tmp_path):
    from uq4r.io.provenance import git_info
    from uq4r.sweep.cli import _split_finished
    from uq4r.sweep.state import read_job

    spec = load_spec(_write_spec(tmp_path))
    out = tmp_path / "out"
    runs = prepare_runs(spec, out, validate(spec))
    commit = git_info()["commit"]
    a, b = runs
    for r, c in ((a, commit), (b, "0" * 40)):
        job = read_job(r.dir)
        (r.dir / "metrics.json").write_text(
            json.dumps({"steps": 4, "commit": c, "config_hash": job["config_hash"], "metrics": {"flow_tau": 1.0}})
        )
        (r.dir / "checkpoints").mkdir()
    todo, notes = _split_finished(runs, keep_finished=False)
    assert todo == [b] and notes[0].startswith(f"skip {a.variant.name} seed 0: finished at commit")
    assert notes[1].startswith(f"rerun {b.variant.name} seed 0: finished at commit 0000000000")
    assert not (b.dir / "metrics.json").exists() and (b.dir / "metrics.0000000000.json").is_file()
    assert not (b.dir / "checkpoints").exists() and (a.dir / "checkpoints").is_dir()
    todo, notes = _split_finished(runs, keep_finished=True)  # b is no longer finished: it runs
    assert todo == [b] and len(notes) == 1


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
    prov = json.loads((run_dir_for(out, dm, 0) / "run.json").read_text())
    assert prov["kind"] == "sweep" and prov["extra"]["variant"] == "dir_mag" and "versions" in prov
    assert m["commit"] == prov["git"]["commit"] and m["config_hash"] and m["truncated"] is False
    err = (run_dir_for(out, ca, 0) / "error.txt").read_text()
    assert "Error" in err and "Traceback" in err
    assert json.loads((run_dir_for(out, ca, 0) / "status.json").read_text())["status"] == "failed"
    md = (out / "results.md").read_text()
    assert "| dir_mag |" in md and "1/1" in md and "Failed runs" in md

    # re-running the same command: the finished run is skipped, the failed one retried (and fixed)
    bad_ckpt.unlink()
    before = (run_dir_for(out, dm, 0) / "metrics.json").stat().st_mtime_ns
    capsys.readouterr()
    # --keep-finished: the checkout may get a new commit meanwhile (same-commit skips: test_resume_skips_...)
    assert main([str(spec_path), "--out", str(out), "--keep-finished"]) == 0
    text = capsys.readouterr().out
    assert "1 finished run(s) skipped; 1 to run" in text and "skip dir_mag seed 0: finished at commit" in text
    assert (run_dir_for(out, dm, 0) / "metrics.json").stat().st_mtime_ns == before
    assert not (run_dir_for(out, ca, 0) / "error.txt").exists()
    assert "Failed runs" not in (out / "results.md").read_text()


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_runs_go_seed_by_seed_with_the_reference_first(tmp_path):
    from uq4r.sweep.cli import _seed_major
    from uq4r.sweep.spec import Run

    spec = load_spec(_spec(seeds=[5, 1], reference="cartesian"))
    dm, ca = spec.variants
    runs = [Run(v, s, tmp_path / f"{v.name}{s}") for v in (dm, ca) for s in (5, 1)]  # variant by variant
    order = [(r.variant.name, r.seed) for r in _seed_major(runs, spec)]
    assert order == [("cartesian", 5), ("dir_mag", 5), ("cartesian", 1), ("dir_mag", 1)]
