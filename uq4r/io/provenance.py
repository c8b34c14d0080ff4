"""Provenance of a run folder: ``run.json`` (which code, which machine, which config) and its one-line summary.

Every folder a run writes (``uq4r train``, ``uq4r quickstart``, a sweep run, ``uq4r eval``) gets
a ``run.json``::

    {"kind": "train", "time": "...", "pid": 123,
     "git": {"commit": "79cfd9e...", "dirty": true, "diff_sha256": "3f2a...", "root": "/work/main"},
     "versions": {"uq4r": ..., "torch": ..., "lightning": ..., "numpy": ..., "python": "3.12.3"},
     "machine": {"cpu": "AMD EPYC ...", "amx": false, "gpu": null, "threads": 1, "hostname": ...},
     "precision": "32-true", "seeds": {"seed": 2024},
     "config": {...resolved...}, "config_hash": "sha256 of its canonical JSON",
     "base_config": "quickstart", "config_diff": {"train.max_steps": [400, 200]}, ...}

Outside a git checkout (or without ``git``) the ``git`` fields are null; nothing here raises on
a missing tool. The commit is that of the checkout the ``uq4r`` package is imported from, not of
the current directory. ``dirty`` counts tracked files only; ``diff_sha256`` hashes ``git diff HEAD``
so two dirty trees with the same commit can still be told apart.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from uq4r.registry import to_plain

__all__ = [
    "RUN_JSON",
    "git_info",
    "versions",
    "machine_info",
    "config_hash",
    "flatten",
    "config_diff",
    "collect_provenance",
    "write_run_json",
    "read_run_json",
    "summary_line",
    "model_config",
    "write_eval_run_json",
]

RUN_JSON = "run.json"


def _git(root: Path, *args: str) -> str | None:
    """Output of ``git -C root args`` (stripped); None when git is missing or fails."""
    try:
        res = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, timeout=20, check=False, env=_git_env()
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if res.returncode != 0:
        return None
    return res.stdout.decode(errors="replace")


def _git_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("GIT_OPTIONAL_LOCKS", "0")  # a status call must not take the index lock of a busy checkout
    return env


def git_info(path: str | os.PathLike | None = None) -> dict[str, Any]:
    """{"commit", "dirty", "diff_sha256", "root"} of the checkout holding ``path`` (default: the uq4r package)."""
    start = Path(path) if path is not None else Path(__file__).resolve().parent
    out: dict[str, Any] = {"commit": None, "dirty": None, "diff_sha256": None, "root": None}
    top = _git(start, "rev-parse", "--show-toplevel")
    if not top:
        return out
    root = Path(top.strip())
    commit = _git(root, "rev-parse", "HEAD")
    if not commit:
        return out
    out["root"] = str(root)
    out["commit"] = commit.strip()
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    diff = _git(root, "diff", "HEAD", "--no-color", "--no-ext-diff")
    out["dirty"] = None if status is None else bool(status.strip())
    if diff is not None:
        out["diff_sha256"] = hashlib.sha256(diff.encode()).hexdigest() if diff else None
    return out


def versions() -> dict[str, str | None]:
    """Versions of uq4r, torch, lightning, numpy and Python (None for a package that is not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name, dist in (("uq4r", "uq4r"), ("torch", "torch"), ("lightning", "lightning"), ("numpy", "numpy")):
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            mod = sys.modules.get(name)
            out[name] = getattr(mod, "__version__", None) if mod is not None else None
    out["python"] = platform.python_version()
    return out


def _cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str | None, bool | None]:
    """(CPU model name, AMX present) from ``/proc/cpuinfo``; (platform.processor() or None, None) elsewhere."""
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return (platform.processor() or None), None
    model, flags = None, None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and flags is None:
            flags = set(value.split())
        if model is not None and flags is not None:
            break
    amx = None if flags is None else any(f.startswith("amx") for f in flags)
    return model, amx


def machine_info() -> dict[str, Any]:
    """{"cpu", "amx", "cores", "gpu", "threads", "omp_num_threads", "hostname"} of this process."""
    cpu, amx = _cpuinfo()
    gpu = None
    threads = None
    torch = sys.modules.get("torch")
    if torch is not None:
        threads = int(torch.get_num_threads())
        try:
            if torch.cuda.is_available():
                gpu = torch.cuda.get_device_name(0)
        except Exception:  # noqa: BLE001 - a broken driver must not stop a run from starting
            gpu = None
    return {
        "cpu": cpu,
        "amx": amx,
        "cores": os.cpu_count(),
        "gpu": gpu,
        "threads": threads,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "hostname": socket.gethostname(),
    }


def config_hash(cfg: Any) -> str:
    """SHA-256 (hex) of the resolved config's canonical JSON (sorted keys): equal configs, equal hashes."""
    text = json.dumps(to_plain(cfg), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """Nested mappings -> {"a.b.c": leaf}; lists stay leaves."""
    node = to_plain(node)
    if isinstance(node, Mapping):
        if not node and prefix:
            return {prefix: {}}
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node}


_ABSENT = "<absent>"


def config_diff(base: Any, cfg: Any) -> dict[str, list[Any]]:
    """{dotted key: [base value, value]} for every leaf that differs ("<absent>" where a side lacks it)."""
    a, b = flatten(base), flatten(cfg)
    return {
        k: [a.get(k, _ABSENT), b.get(k, _ABSENT)]
        for k in sorted(set(a) | set(b))
        if a.get(k, _ABSENT) != b.get(k, _ABSENT)
    }


def _base_of(cfg: Any, base: Any) -> tuple[str | None, Any]:
    """(name, resolved base config) to diff against: ``base`` (name/path/mapping) or the shipped config ``cfg.name``."""
    from uq4r.config import load_config

    name = base
    if name is None:
        plain = to_plain(cfg)
        name = plain.get("name") if isinstance(plain, Mapping) else None
    if name is None:
        return None, None
    if isinstance(name, Mapping):
        return "<mapping>", name
    try:
        return str(name), load_config(str(name))
    except (KeyError, ValueError, TypeError, FileNotFoundError, OSError):
        return str(name), None


def collect_provenance(
    cfg: Any = None,
    *,
    kind: str = "train",
    base: Any = None,
    seeds: Mapping[str, Any] | None = None,
    precision: str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``run.json`` record for a run of ``cfg`` (a resolved config or None): code, machine, config, hash, diff."""
    plain = to_plain(cfg) if cfg is not None else None
    if seeds is None:
        seeds = {"seed": plain.get("seed")} if isinstance(plain, Mapping) and "seed" in plain else {}
    if precision is None and isinstance(plain, Mapping):
        precision = (plain.get("train") or {}).get("precision")
    base_name, base_cfg = _base_of(plain, base) if plain is not None else (None, None)
    return {
        "kind": kind,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "pid": os.getpid(),
        "argv": list(sys.argv),
        "cwd": os.getcwd(),
        "git": git_info(),
        "versions": versions(),
        "machine": machine_info(),
        "precision": precision,
        "seeds": dict(seeds),
        "config_hash": config_hash(plain) if plain is not None else None,
        "base_config": base_name,
        "config_diff": config_diff(base_cfg, plain) if base_cfg is not None else None,
        "extra": dict(extra or {}),
        "config": plain,
    }


def read_run_json(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The ``run.json`` of a folder as a dict; None when missing or unreadable."""
    try:
        data = json.loads((Path(run_dir) / RUN_JSON).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_run_json(
    run_dir: str | os.PathLike,
    cfg: Any = None,
    *,
    kind: str | None = None,
    base: Any = None,
    seeds: Mapping[str, Any] | None = None,
    precision: str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``run_dir/run.json`` (atomically) for a run starting now -> the record.

    A second call from the same process (``uq4r quickstart`` or a sweep worker, then ``fit``) keeps the
    first call's ``kind``, ``base_config``, ``config_diff`` and ``extra`` unless given again. A call
    from another process (a resumed run) keeps the earlier starts as ``previous`` (commit, time, kind).
    """
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    old = read_run_json(d)
    previous: list[dict[str, Any]] = []
    if old is not None and "git" in old:
        if old.get("pid") == os.getpid():  # the same run, described again (after the caller changed the config)
            kind = kind if kind is not None else old.get("kind")
            if base is None and old.get("base_config") not in (None, "<mapping>"):
                base = old["base_config"]
            extra = {**(old.get("extra") or {}), **(extra or {})}
            previous = list(old.get("previous") or [])
        else:  # a restart in the same folder (resume): keep what ran before
            g = old.get("git") or {}
            previous = [
                *(old.get("previous") or []),
                {
                    "time": old.get("time"),
                    "kind": old.get("kind"),
                    "commit": g.get("commit"),
                    "dirty": g.get("dirty"),
                    "config_hash": old.get("config_hash"),
                },
            ]
            kind = kind if kind is not None else old.get("kind")
    rec = collect_provenance(cfg, kind=kind or "train", base=base, seeds=seeds, precision=precision, extra=extra)
    if previous:
        rec["previous"] = previous
    tmp = d / (RUN_JSON + ".tmp")
    tmp.write_text(json.dumps(rec, indent=2, default=str))
    os.replace(tmp, d / RUN_JSON)
    return rec


def summary_line(rec: Mapping[str, Any]) -> str:
    """One line: kind, commit (+dirty, diff hash), versions, machine, threads, precision, seeds, config hash."""
    g = rec.get("git") or {}
    v = rec.get("versions") or {}
    m = rec.get("machine") or {}
    commit = (g.get("commit") or "no-git")[:10]
    if g.get("dirty"):
        commit += f"+dirty({(g.get('diff_sha256') or '')[:8]})"
    where = f"gpu {m['gpu']}" if m.get("gpu") else f"cpu {m.get('cpu') or '?'} (AMX {'yes' if m.get('amx') else 'no'})"
    seeds = ",".join(f"{k}={s}" for k, s in (rec.get("seeds") or {}).items()) or "-"
    ndiff = len(rec.get("config_diff") or {})
    return (
        f"uq4r {rec.get('kind', 'run')}: commit {commit}; uq4r {v.get('uq4r')} torch {v.get('torch')} "
        f"lightning {v.get('lightning')} numpy {v.get('numpy')} python {v.get('python')}; {where}, "
        f"{m.get('threads')} threads; precision {rec.get('precision')}; seeds {seeds}; "
        f"config {(rec.get('config_hash') or '-')[:12]} ({ndiff} keys differ from {rec.get('base_config') or '-'})"
    )


def model_config(model: Any) -> Any:
    """The config a model was built from (``model.config``), looking through wrappers (``.model`` / ``.module``)."""
    for _ in range(4):
        if model is None:
            return None
        cfg = getattr(model, "config", None)
        if cfg is not None:
            return cfg
        model = getattr(model, "model", None) or getattr(model, "module", None)
    return None


def write_eval_run_json(out_dir: str | os.PathLike, model: Any, args: Any) -> dict[str, Any]:
    """``run.json`` of a ``uq4r eval`` output folder: the model's config, the eval seed, precision and options."""
    opts = {k: v for k, v in vars(args).items() if isinstance(v, (str, int, float, bool, list, type(None)))}
    return write_run_json(
        out_dir,
        model_config(model),
        kind="eval",
        seeds={"eval_seed": opts.get("seed")},
        precision=None if opts.get("precision") is None else str(opts["precision"]),
        extra={"options": opts},
    )
