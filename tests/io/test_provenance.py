import hashlib
import json
import os
import shutil
import subprocess

import pytest

from uq4r.io import provenance as prov


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_info_commit_dirty_and_diff_hash(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.txt").write_text("one\n")
    _git(repo, "add", "a.txt")
    _git(repo, "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-q", "-m", "x")
    head = _git(repo, "rev-parse", "HEAD").strip()
    info = prov.git_info(repo)
    assert info["commit"] == head and info["dirty"] is False and info["diff_sha256"] is None
    (repo / "untracked.txt").write_text("not part of the tree\n")
    assert prov.git_info(repo)["dirty"] is False  # only tracked files count
    (repo / "a.txt").write_text("two\n")
    diff = _git(repo, "diff", "HEAD", "--no-color")
    info = prov.git_info(repo)
    assert info["dirty"] is True and info["diff_sha256"] == hashlib.sha256(diff.encode()).hexdigest()


def test_outside_a_checkout_the_git_fields_are_null(tmp_path, monkeypatch):
    assert prov.git_info(tmp_path) == {"commit": None, "dirty": None, "diff_sha256": None, "root": None}
    monkeypatch.setenv("PATH", str(tmp_path))  # no git at all
    assert prov.git_info()["commit"] is None
    rec = prov.write_run_json(tmp_path / "run", {"seed": 3, "train": {"precision": "bf16-mixed"}}, kind="train")
    assert rec["git"]["commit"] is None and rec["seeds"] == {"seed": 3} and rec["precision"] == "bf16-mixed"
    assert "commit no-git" in prov.summary_line(rec)


def test_cpu_model_and_amx_from_cpuinfo(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text(
        "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n\n"
        "processor\t: 1\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\n"
    )
    assert prov._cpuinfo(str(f)) == ("Intel(R) Xeon(R) Platinum 8480+", True)
    f.write_text("model name\t: AMD EPYC 7B13\nflags\t\t: fpu sse avx2\n")
    assert prov._cpuinfo(str(f)) == ("AMD EPYC 7B13", False)
    assert prov._cpuinfo(str(tmp_path / "missing"))[1] is None


def test_config_hash_and_diff():
    a = {"train": {"lr": 1e-3, "max_steps": 400}, "seed": 1}
    b = {"seed": 1, "train": {"max_steps": 400, "lr": 1e-3}}  # same config, other key order
    assert prov.config_hash(a) == prov.config_hash(b)
    expected = hashlib.sha256(json.dumps(a, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert prov.config_hash(a) == expected
    c = {"train": {"lr": 1e-3, "max_steps": 200, "new": [1, 2]}, "seed": 1}
    assert prov.config_diff(a, c) == {"train.max_steps": [400, 200], "train.new": ["<absent>", [1, 2]]}
    assert prov.config_hash(c) != prov.config_hash(a)


def test_run_json_against_a_shipped_base_and_its_one_line(tmp_path):
    from uq4r.config import load_config

    cfg = load_config("quickstart", ["train.max_steps=7", "seed=5"])
    rec = prov.write_run_json(tmp_path, cfg, kind="quickstart", base="quickstart")
    on_disk = json.loads((tmp_path / "run.json").read_text())
    assert on_disk["config_hash"] == prov.config_hash(cfg) and on_disk["config"]["train"]["max_steps"] == 7
    base = load_config("quickstart")
    assert on_disk["config_diff"] == {"seed": [base.seed, 5], "train.max_steps": [base.train.max_steps, 7]}
    v = on_disk["versions"]
    assert v["torch"] and v["numpy"] and v["python"].count(".") == 2
    m = on_disk["machine"]
    assert m["cores"] == os.cpu_count() and (m["gpu"] or m["cpu"])
    line = prov.summary_line(rec)
    assert "\n" not in line and "quickstart" in line and "seeds seed=5" in line and rec["config_hash"][:12] in line
    # a second call of the same process (fit after quickstart) keeps kind and base, re-diffs the changed config
    cfg.train.time_budget_minutes = 1.5
    rec2 = prov.write_run_json(tmp_path, cfg)
    assert rec2["kind"] == "quickstart" and rec2["config_diff"]["train.time_budget_minutes"][1] == 1.5
    # another process (a resume) keeps the earlier start
    data = json.loads((tmp_path / "run.json").read_text())
    data["pid"] = -1
    (tmp_path / "run.json").write_text(json.dumps(data))
    rec3 = prov.write_run_json(tmp_path, cfg)
    assert rec3["previous"][0]["config_hash"] == rec2["config_hash"] and rec3["kind"] == "quickstart"
