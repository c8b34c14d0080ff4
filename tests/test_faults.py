"""Issue 16, case by case: never lose a user's files or runs, never run code from a checkpoint, fail loudly.

Each test is one row of docs/reliability.md. Signals, ``--debug`` and ``uq4r --help`` run a real
``uq4r`` process; exit codes of other cases go through ``uq4r.cli.main`` in this process (the
same code path, without paying an interpreter start per case).
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_lit_train import TINY, _cfg

from uq4r.cli import main as cli
from uq4r.errors import UserError
from uq4r.io import safety
from uq4r.io.checkpoint import read_checkpoint

PREDICT = [
    "--config",
    "uq4r_tiny",
    "--max-side",
    "28",
    "--frames",
    "0:2",
    "--track-grid",
    "2",
    "--flow-stride",
    "2",
    "--no-progress",
]
# a run that never ends by itself: only a signal stops it
ENDLESS = [*TINY, "train.max_steps=100000", "train.checkpoint_every=0", "train.warmup_steps=1"]


def _uq4r_exe() -> list[str]:
    exe = shutil.which("uq4r")
    return [exe] if exe else [sys.executable, "-c", "import sys; from uq4r.cli import main; sys.exit(main())"]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env.pop("UQ4R_DEBUG", None)
    env.update(extra)
    return env


def _run(args: list[str], **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([*_uq4r_exe(), *args], capture_output=True, text=True, timeout=300, env=_env(**env))


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("uq4r: warning:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _cli_fail(argv: list[str], capsys, code: int = 2) -> str:
    """uq4r.cli.main(argv) must exit with ``code`` and one stderr line -> that line."""
    capsys.readouterr()
    assert cli(argv) == code
    return _one_line(capsys.readouterr().err)


@pytest.fixture
def frames(tmp_path) -> Path:
    """A folder of 3 small PNG frames plus a file of the user's."""
    d = tmp_path / "frames"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(d / f"{i}.png"), rng.integers(0, 255, (28, 42, 3), dtype=np.uint8))
    (d / "notes.txt").write_text("mine")
    return d


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _train(out: Path, *extra: str) -> Path:
    from uq4r.lit.train import fit

    return fit(_cfg(*extra), out, progress=False)


# ----------------------------------------------------------------------------- data loss: predict
def test_predict_out_equal_to_or_above_the_input_is_refused(frames, capsys):
    before = _tree(frames.parent)
    for out in (frames, frames.parent):
        err = _cli_fail(["predict", str(frames), "--out", str(out), "--overwrite", *PREDICT], capsys)
        assert "input" in err and "choose another --out" in err
    assert _tree(frames.parent) == before


def test_overwrite_replaces_only_a_folder_uq4r_wrote(frames, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("keep")
    err = _cli_fail(["predict", str(frames), "--out", str(mine), "--overwrite", *PREDICT], capsys)
    assert ".uq4r-output marker" in err and (mine / "thesis.tex").read_text() == "keep"
    out = tmp_path / "pred"
    assert cli(["predict", str(frames), "--out", str(out), *PREDICT]) == 0
    assert safety.has_marker(out)
    first = (out / "meta.json").stat().st_mtime_ns
    assert cli(["predict", str(frames), "--out", str(out), "--overwrite", *PREDICT]) == 0
    assert (out / "meta.json").stat().st_mtime_ns != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "mine", "pred"]  # no temp / lock left


@pytest.mark.slow
def test_a_concurrent_run_on_the_same_out_fails_clearly(frames, tmp_path):
    out = tmp_path / "pred"
    with safety.output_lock(out):  # what a first, still running `uq4r predict --out pred` holds
        proc = _run(["predict", str(frames), "--out", str(out), *PREDICT])
    assert proc.returncode == 2
    assert "another uq4r run" in _one_line(proc.stderr) and str(os.getpid()) in proc.stderr
    assert not out.exists()


def test_the_final_swap_never_replaces_what_appeared_or_changed_meanwhile(tmp_path):
    out = tmp_path / "res"
    with pytest.raises(UserError, match="appeared while this run wrote") as err:
        with safety.AtomicOutput(out, "test") as tmp:
            (tmp / "result.txt").write_text("new")
            out.mkdir()
            (out / "users.txt").write_text("theirs")
    assert (out / "users.txt").read_text() == "theirs"
    kept = Path(str(err.value).rsplit(" ", 1)[-1])
    assert (kept / "result.txt").read_text() == "new"

    done = tmp_path / "done"
    with safety.AtomicOutput(done, "test") as tmp:
        (tmp / "a.txt").write_text("1")
    with pytest.raises(UserError, match="changed .*'added_by_user.txt' was added"):
        with safety.AtomicOutput(done, "test", overwrite=True) as tmp:
            (tmp / "a.txt").write_text("2")
            (done / "added_by_user.txt").write_text("theirs")  # a file put in while predict runs
    assert (done / "added_by_user.txt").read_text() == "theirs" and (done / "a.txt").read_text() == "1"


@pytest.mark.slow
def test_sigterm_of_predict_leaves_no_temp_folder(frames, tmp_path):
    out = tmp_path / "pred"
    proc = subprocess.Popen(
        [*_uq4r_exe(), "predict", str(frames), "--out", str(out), *PREDICT],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    partial = tmp_path / f".pred.partial-{proc.pid}"
    deadline = time.time() + 120
    while not partial.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert partial.exists(), "predict never started writing"
    proc.send_signal(signal.SIGTERM)
    err = _finish(proc, 120)
    assert proc.returncode == 143, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


@pytest.mark.slow
def test_stale_temp_files_of_dead_processes_are_cleaned_at_next_start(tmp_path):
    dead = 2**22 + 12345  # above Linux's default pid_max: no such process
    out = tmp_path / "res"
    for name in (f".res.partial-{dead}", f".res.old-{dead}"):
        (tmp_path / name).mkdir()
    alive = tmp_path / f".res.partial-{os.getppid()}"
    alive.mkdir()
    with safety.AtomicOutput(out, "test") as tmp:
        (tmp / "x").write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == [alive.name, "res"]

    run = tmp_path / "run"
    _train(run, "train.max_steps=2")
    ckdir = run / "checkpoints"
    (ckdir / f".last.ckpt.{dead}.abcd1234.tmp").write_bytes(b"half a checkpoint")  # SIGKILL during a save
    (ckdir / ".last.ckpt.k2j4h5g6.tmp").write_bytes(b"older uq4r: no pid in the name")
    from uq4r.lit.train import fit

    fit(_cfg("train.max_steps=3"), run, resume=True, progress=False)
    assert sorted(p.name for p in ckdir.iterdir()) == ["last.ckpt"]


# ----------------------------------------------------------------------------- data loss: train
@pytest.mark.slow
def test_train_refuses_an_existing_run_without_resume_or_overwrite(tmp_path, capsys):
    run = tmp_path / "run"
    ckpt = _train(run, "train.max_steps=4")
    before = ckpt.read_bytes()
    err = _cli_fail(["train", "uq4r_tiny", *TINY, "train.max_steps=3", "--out", str(run)], capsys)
    assert "holds an earlier run" in err and "--resume" in err and "--overwrite" in err
    assert ckpt.read_bytes() == before
    # --overwrite starts the run again; --resume continues it
    assert (
        cli(["train", "uq4r_tiny", *TINY, "train.max_steps=2", "--out", str(run), "--overwrite", "--no-progress"]) == 0
    )
    assert read_checkpoint(ckpt)["global_step"] == 2
    assert cli(["train", "uq4r_tiny", *TINY, "train.max_steps=3", "--out", str(run), "--resume", "--no-progress"]) == 0
    assert read_checkpoint(ckpt)["global_step"] == 3


def test_train_overwrite_needs_the_marker(tmp_path, capsys):
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "config.yaml").write_text("model: {}\n")  # someone else's (or an old) run folder
    err = _cli_fail(["train", "uq4r_tiny", *TINY, "--out", str(legacy), "--overwrite"], capsys)
    assert ".uq4r-output marker" in err and (legacy / "config.yaml").read_text() == "model: {}\n"


def test_resume_with_a_changed_model_fails_before_writing(tmp_path, capsys):
    run = tmp_path / "run"
    _train(run, "train.max_steps=2")
    cfg_before = (run / "config.yaml").read_bytes()
    err = _cli_fail(["train", "uq4r_tiny", *TINY, "model.dim=16", "--out", str(run), "--resume"], capsys)
    assert "cannot resume" in err and "model.dim (32 in the checkpoint, 16 now)" in err
    assert (run / "config.yaml").read_bytes() == cfg_before
    assert len(list((run / "csv").iterdir())) == 1  # no new log version either


def test_a_second_train_on_a_locked_folder_fails(tmp_path, capsys):
    run = tmp_path / "run"
    with safety.output_lock(run):
        err = _cli_fail(["train", "uq4r_tiny", *TINY, "train.max_steps=2", "--out", str(run)], capsys)
    assert "another uq4r run" in err and not run.exists()


def _finish(proc: subprocess.Popen, timeout: float = 180) -> str:
    """Wait for ``proc`` -> its remaining stderr; a hang kills it and fails with its last lines."""
    try:
        return proc.communicate(timeout=timeout)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        err = proc.communicate()[1]
        raise AssertionError(f"uq4r did not exit within {timeout:.0f} s after the signal:\n{err[-3000:]}") from None


def _wait_for_step(proc: subprocess.Popen, step: int, lines: list[str]) -> None:
    """Read the run's plain progress lines (stderr is a pipe, not a terminal) until ``step``."""
    deadline = time.time() + 180
    while time.time() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("uq4r train: step ") and int(line.split()[3]) >= step:
            return
    raise AssertionError(f"training never reached step {step}:\n" + "".join(lines[-30:]))


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_saves_the_current_step_and_resume_continues_there(tmp_path, sig, code):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [*_uq4r_exe(), "train", "uq4r_tiny", *ENDLESS, "--out", str(run)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    lines: list[str] = []
    _wait_for_step(proc, 3, lines)
    proc.send_signal(sig)
    rest = _finish(proc)
    assert proc.returncode == code, rest[-3000:]
    log = "".join(lines) + rest
    assert "\r" not in log and "\x1b[" not in log, "progress bar escapes in a redirected log"
    last = rest.strip().splitlines()[-1]
    assert last.startswith("uq4r train: stopped at step ") and "resume with: uq4r train uq4r_tiny" in last
    step = int(last.split()[5])
    printed = [int(ln.split()[3]) for ln in log.splitlines() if ln.startswith("uq4r train: step ")]
    assert step >= max(printed)  # nothing lost: the checkpoint holds the step the signal interrupted
    assert read_checkpoint(run / "checkpoints" / "last.ckpt")["global_step"] == step
    # the printed command resumes at that step (here with a stop two steps on)
    cmd = shlex.split(last.split("resume with: ", 1)[1])[1:] + [f"train.max_steps={step + 2}"]
    done = _run(cmd)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"training from step {step} " in done.stderr
    assert read_checkpoint(run / "checkpoints" / "last.ckpt")["global_step"] == step + 2


@pytest.mark.slow
def test_slurm_requeue_signal_uses_lightnings_auto_requeue(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    calls = tmp_path / "scontrol.log"
    fake = bin_dir / "scontrol"
    fake.write_text(f'#!/bin/sh\necho "$@" >> {calls}\n')
    fake.chmod(0o755)
    slurm = {
        "SLURM_JOB_ID": "4242",
        "SLURM_JOB_NAME": "uq4r-train",
        "SLURM_NTASKS": "1",
        "SLURM_PROCID": "0",
        "SLURM_LOCALID": "0",
        "SLURM_NODEID": "0",
        "SLURM_NNODES": "1",
        "SLURM_NODELIST": "localhost",
        "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
    }
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [*_uq4r_exe(), "train", "uq4r_tiny", *ENDLESS, "--out", str(run)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(**slurm),
    )
    lines: list[str] = []
    _wait_for_step(proc, 2, lines)
    # SLURM's warning before preemption (--signal=USR1@90); several, at random points of a step: run
    # inside the signal, Lightning's handler deadlocked on the TensorBoard writer's lock
    for _ in range(4):
        proc.send_signal(signal.SIGUSR1)
        time.sleep(0.15)
    deadline = time.time() + 120
    while not (calls.exists() and list(run.glob("hpc_ckpt_*.ckpt"))) and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # then SLURM ends the job
    err = _finish(proc)
    requeues = calls.read_text().splitlines()
    assert requeues and set(requeues) == {"requeue 4242"}
    assert (run / "hpc_ckpt_1.ckpt").is_file() and proc.returncode == 143, err[-3000:]
    step = read_checkpoint(run / "checkpoints" / "last.ckpt")["global_step"]
    # the requeued job reruns the same command (no --resume) and continues from the newest checkpoint
    again = _run(
        ["train", "uq4r_tiny", *ENDLESS, f"train.max_steps={step + 1}", "--out", str(run)],
        **slurm,
        SLURM_RESTART_COUNT="1",
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"training from step {step} " in again.stderr
    assert read_checkpoint(run / "checkpoints" / "last.ckpt")["global_step"] == step + 1


# ----------------------------------------------------------------------------- code execution
class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_runs_code_is_refused_and_runs_nothing(tmp_path, frames, capsys):
    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "config_yaml": "model: {}\n", "payload": _Evil(marker)}, evil)
    err = _cli_fail(
        ["predict", str(frames), "--checkpoint", str(evil), "--out", str(tmp_path / "p"), "--no-progress"], capsys
    )
    assert "refusing to load checkpoint" in err and "posix.system" in err
    err = _cli_fail(["eval", "--checkpoint", str(evil), "--num-clips", "1", "--out", str(tmp_path / "e")], capsys)
    assert "refusing to load checkpoint" in err
    from uq4r.lit.train import fit
    from uq4r.lit.trainer import AtomicCheckpointIO

    with pytest.raises(UserError, match="refusing"):
        AtomicCheckpointIO().load_checkpoint(evil)
    run = tmp_path / "run"
    _train(run, "train.max_steps=2")
    shutil.copy(evil, run / "checkpoints" / "last.ckpt")  # a planted run folder
    with pytest.raises(UserError, match="refusing"):
        fit(_cfg("train.max_steps=4"), run, resume=True, progress=False)
    assert not marker.exists(), "the pickle's os.system ran"
    assert not (tmp_path / "p").exists() and not (tmp_path / "e").exists()


@pytest.mark.slow
def test_a_real_training_checkpoint_loads_weights_only(tmp_path):
    ckpt = _train(tmp_path / "run", "train.max_steps=2")
    state = torch.load(ckpt, map_location="cpu", weights_only=True)  # what every uq4r reader does
    assert state["global_step"] == 2 and "optimizer_states" in state and "loops" in state


# ----------------------------------------------------------------------------- silent wrong results
@pytest.mark.parametrize(
    "override,match",
    [
        ("train.lr=-0.01", "train.lr must be a number > 0, got -0.01"),
        ("train.lr=abc", "train.lr must be a number > 0, got 'abc'"),
        ("train.max_steps=0", "train.max_steps must be an integer >= 1, got 0"),
        ("train.grad_clip=-1", "train.grad_clip must be a number >= 0 or null"),
        ("train.checkpoint_every=-5", "train.checkpoint_every must be an integer >= 0"),
        ("train.warmup_steps=1.5", "train.warmup_steps must be an integer >= 0"),
    ],
)
def test_bad_config_values_fail_before_anything_runs(tmp_path, capsys, override, match):
    out = tmp_path / "run"
    assert match in _cli_fail(["train", "uq4r_tiny", *TINY, override, "--out", str(out)], capsys)
    assert not out.exists()


def test_bad_budgets_fail_before_anything_runs(tmp_path, capsys):
    for cmd in (["train", "uq4r_tiny", *TINY], ["quickstart", "--config", "uq4r_tiny", *TINY]):
        out = tmp_path / cmd[0]
        err = _cli_fail([*cmd, "--budget-minutes", "-1", "--out", str(out)], capsys)
        assert "--budget-minutes must be a number of minutes > 0, got -1" in err and not out.exists()
    err = _cli_fail(
        ["quickstart", "--config", "uq4r_tiny", *TINY, "train.lr=abc", "--out", str(tmp_path / "q")], capsys
    )
    assert "train.lr" in err  # before quickstart's untrained evaluation


@pytest.mark.slow
def test_a_non_finite_loss_stops_at_once_and_keeps_the_last_finite_checkpoint(tmp_path, monkeypatch, capsys):
    from uq4r.lit.module import UQ4RModule

    real = UQ4RModule.compute_loss
    calls = {"n": 0}

    def poisoned(self, batch):
        total, logs = real(self, batch)
        calls["n"] += 1
        if calls["n"] >= 4:  # the 4th optimizer step diverges
            name = sorted(logs)[0]
            logs = {**logs, name: logs[name] * float("nan")}
            total = total + logs[name]
        return total, logs

    monkeypatch.setattr(UQ4RModule, "compute_loss", poisoned)
    run = tmp_path / "run"
    err = _cli_fail(
        ["train", "uq4r_tiny", *TINY, "train.max_steps=50", "--out", str(run), "--no-progress"], capsys, code=1
    )
    assert "the loss is nan at step 4" in err and "=nan" in err and "last finite checkpoint is kept" in err
    state = read_checkpoint(run / "checkpoints" / "last.ckpt")
    assert state["global_step"] == 2  # checkpoint_every=2: the save at step 2, nothing after the NaN
    assert all(bool(torch.isfinite(v).all()) for v in state["state_dict"].values() if v.is_floating_point())


@pytest.mark.slow
def test_a_checkpoint_with_non_finite_weights_is_never_written(tmp_path, monkeypatch, capsys):
    from uq4r.lit.callbacks import PeriodicCheckpoint

    real = PeriodicCheckpoint.on_train_batch_end

    def poison_then_save(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == 4:  # a step whose finite loss gave NaN gradients
            with torch.no_grad():
                next(pl_module.parameters()).fill_(float("nan"))
        real(self, trainer, pl_module, outputs, batch, batch_idx)

    monkeypatch.setattr(PeriodicCheckpoint, "on_train_batch_end", poison_then_save)
    run = tmp_path / "run"
    err = _cli_fail(
        ["train", "uq4r_tiny", *TINY, "train.max_steps=6", "--out", str(run), "--no-progress"], capsys, code=1
    )
    assert "is NaN or inf after step 4" in err and "last finite checkpoint is kept" in err
    assert read_checkpoint(run / "checkpoints" / "last.ckpt")["global_step"] == 2


def test_encode_input_rules():
    from uq4r.factory import create_model

    model = create_model(
        "uq4r_tiny", dim=32, **{"backbone.embed_dim": 32, "backbone.depth": 4, "backbone.out_layers": [0, 1, 2, 3]}
    ).eval()
    u8 = torch.randint(0, 256, (1, 2, 3, 28, 28), dtype=torch.uint8)
    with torch.no_grad():
        ref = model.encode(u8.float() / 255).targets
        torch.testing.assert_close(model.encode(u8).targets, ref)  # uint8 is divided by 255
        torch.testing.assert_close(model.encode(u8.double() / 255).targets, ref)  # float64 is cast
        for bad, fix in ((u8.float(), "divide by 255 or pass uint8"), (u8.float() / 127.5 - 1, "(x + 1) / 2")):
            with pytest.raises(ValueError, match=r"must lie in \[0, 1\], found values in \[") as err:
                model.encode(bad)
            assert fix in str(err.value)
        with pytest.raises(ValueError, match="NaN or inf"):
            model.encode(torch.full((1, 2, 3, 28, 28), float("nan")))
        with pytest.raises(ValueError, match="got dtype torch.int32"):
            model.encode(u8.int())


def test_uv_outside_the_image_samples_the_border():
    from uq4r.decoders.sampling import sample_views

    vol = torch.randn(1, 8, 2, 5, 7)
    W, H = 7, 5
    border = torch.tensor([[[1 - 1 / W, -1 + 1 / H]]])  # centre of the top-right pixel
    for far in ((1.0, -1.0), (3.0, -1.5), (1e3, -1e3)):
        out = sample_views(vol, torch.tensor([[far]]), torch.zeros(1, 1, dtype=torch.long))
        torch.testing.assert_close(out, sample_views(vol, border, torch.zeros(1, 1, dtype=torch.long)))


@pytest.mark.parametrize("side", ["0", "13", "-5"])
def test_predict_max_side_below_one_patch_is_refused(frames, tmp_path, capsys, side):
    err = _cli_fail(
        ["predict", str(frames), "--out", str(tmp_path / "p"), "--config", "uq4r_tiny", "--max-side", side], capsys
    )
    assert f"--max-side must be >= 14 (one 14-pixel patch), got {side}" in err


def test_eval_override_on_a_checkpoint_applies_or_fails_clearly(tmp_path, capsys):
    from uq4r.eval.protocols import _build_model
    from uq4r.factory import create_model
    from uq4r.io.checkpoint import save_model_checkpoint

    ckpt = save_model_checkpoint(create_model("uq4r_tiny"), tmp_path / "tiny.pt")
    err = _cli_fail(
        ["eval", "--checkpoint", str(ckpt), "--override", "model.dim=128", "--out", str(tmp_path / "e")], capsys
    )
    assert "--override model.dim=128 does not fit the weights of checkpoint" in err
    model, _ = _build_model(None, str(ckpt), ["model.chunk_size=123"], "cpu")
    assert model.chunk_size == 123  # an override the weights allow applies


def test_a_random_bytes_condition_npz_is_named(tmp_path, capsys):
    scene = tmp_path / "scene"
    (scene / "rgb").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(scene / "rgb" / f"{i}.png"), np.zeros((28, 28, 3), np.uint8))
    (scene / "condition.npz").write_bytes(os.urandom(256))
    err = _cli_fail(["eval", "uq4r_tiny", "--data", str(scene), "--out", str(tmp_path / "e")], capsys)
    assert f"cannot read {scene / 'condition.npz'}" in err


def test_a_video_shorter_than_its_container_says_warns(tmp_path):
    from uq4r.predict import read_input_frames

    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (42, 28))
    for _ in range(8):
        w.write(np.random.default_rng(0).integers(0, 255, (28, 42, 3), dtype=np.uint8))
    w.release()
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])  # the header still says 8 frames
    with pytest.warns(RuntimeWarning, match=r"container says 8 frames but \d decoded"):
        x, idx, _ = read_input_frames(path, max_side=28)
    assert 0 < len(idx) < 8


def test_check_parity_fails_when_a_reference_output_is_missing(tmp_path, capsys):
    from test_parity import _other_config

    from uq4r.apps import parity
    from uq4r.apps.parity import make_vggt_fixture as make_fixture

    fx = make_fixture(_other_config(), torch.rand(1, 2, 3, 28, 28))
    del fx["aggregated_tokens"]
    path = tmp_path / "fx.pt"
    torch.save(fx, path)
    assert parity.main([str(path)]) == 1
    out = capsys.readouterr().out
    assert "aggregated_tokens" in out and "reference output missing" in out and "FAIL" in out


def test_demo_overrides_are_yaml_values(capsys):
    from uq4r.cli import _model_overrides

    assert _model_overrides(["dim=32", "model.decoder.num_blocks=1", "backbone.out_layers=[0,1,1,1]"]) == {
        "dim": 32,
        "decoder.num_blocks": 1,
        "backbone.out_layers": [0, 1, 1, 1],
    }
    assert cli(["demo", "--views", "2", "--size", "28", "28", "--queries", "8", "dim=32", "backbone.embed_dim=32"]) == 0
    assert "params=" in capsys.readouterr().out


def test_quickstart_trains_on_the_clock_whatever_the_probe_says(tmp_path, monkeypatch):
    import uq4r.apps.quickstart as qs
    import uq4r.lit.train as train

    seen = {}

    class Captured(Exception):
        pass

    def fake_fit(cfg, out_dir, budget_minutes=None, **kw):
        seen.update(max_steps=int(cfg.train.max_steps), budget=budget_minutes)
        raise Captured

    # a probe timed while another process held the CPU: 3.69 s/step, about 30 steps of a 2-minute budget
    monkeypatch.setattr(qs, "probe_step_seconds", lambda cfg: 3.69)
    monkeypatch.setattr(train, "fit", fake_fit)
    with pytest.raises(Captured):
        qs.run_quickstart(
            tmp_path / "q", budget_minutes=2.0, overrides=TINY, eval_clips=1, progress=False, config="uq4r_tiny"
        )
    assert seen["max_steps"] >= 10**6  # no step cap from the probe: the wall clock ends training
    # the budget less what already ran and the reserve for evaluation and pictures (12 s margin at 2 min)
    assert 1.0 < seen["budget"] < 2.0 - 12 / 60


def test_quickstart_training_time_is_the_budget_less_what_ran_and_a_reserve():
    from uq4r.apps.quickstart import training_minutes

    # 30 min: 10 s of probe + 5 s of baseline evaluation so far; reserve 2 x 5 s + 30 s
    assert training_minutes(30.0, 15.0, 5.0) == pytest.approx(30.0 - (15 + 10 + 30) / 60)
    assert training_minutes(1.0, 3.0, 1.0) == pytest.approx(1.0 - (3 + 2 + 6) / 60)  # margin 10 % below 5 min
    with pytest.raises(ValueError, match="leaves no time to train: the probe took 40 s and evaluation 20 s"):
        training_minutes(1.0, 60.0, 20.0)


# ----------------------------------------------------------------------------- loud failures
@pytest.mark.slow
def test_user_errors_are_one_line_exit_2_and_debug_shows_the_traceback(frames, tmp_path):
    args = ["predict", str(frames), "--out", str(tmp_path / "p"), "--config", "uq4r_tiny", "--max-side", "0"]
    plain = _run(args)
    assert plain.returncode == 2 and _one_line(plain.stderr).startswith("uq4r predict: error: --max-side")
    debug = _run(["--debug", *args])
    assert debug.returncode == 1 and "Traceback" in debug.stderr and "UserError" in debug.stderr


def test_help_is_fast_and_imports_no_torch():
    probe = (
        "import sys; sys.argv = ['uq4r', '--help']; from uq4r.cli import main; main(); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, env=_env())
    assert out.stdout.strip().splitlines()[-1] == "False"
    best = min(_timed(["--help"]) for _ in range(3))
    assert best < 1.0, f"uq4r --help took {best:.2f} s"


def _timed(args: list[str]) -> float:
    t0 = time.perf_counter()
    assert _run(args).returncode == 0
    return time.perf_counter() - t0


def test_failed_runs_leave_no_run_like_folder(tmp_path, capsys):
    out = tmp_path / "run"
    _cli_fail(["train", "uq4r_tiny", *TINY, "loss.terms.point.name=pointt", "--out", str(out)], capsys)
    assert not out.exists()


def test_quickstart_overwrite_replaces_only_an_earlier_uq4r_folder(tmp_path):
    from uq4r.config import load_config
    from uq4r.errors import UserError
    from uq4r.io.safety import write_marker
    from uq4r.lit.validate import check_quickstart

    cfg = load_config("quickstart")
    out = tmp_path / "qs"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not empty"):
        check_quickstart(cfg, out, 1.0)
    with pytest.raises(UserError, match="marker"):
        check_quickstart(cfg, out, 1.0, overwrite=True)  # not written by uq4r: never replaced
    write_marker(out, "uq4r quickstart")
    check_quickstart(cfg, out, 1.0, overwrite=True)  # an earlier uq4r run may be replaced
    assert (out / "notes.txt").read_text() == "mine"  # the check itself removes nothing
