"""The ``uq4r`` command line: one entry point, one sub-command per job.

Sub-commands import their implementation lazily so ``uq4r --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable

__all__ = ["main", "SUBCOMMANDS"]

# name -> (module:function taking argv, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("uq4r.cli:demo_main", "build the tiny model, encode a generated clip, answer sparse and dense queries"),
    "list": ("uq4r.cli:list_main", "list registered components (by role or name glob) and shipped configs"),
    "describe": ("uq4r.cli:describe_main", "one component: its arguments with defaults, declared inputs and outputs"),
    "config": ("uq4r.cli:config_main", "print a resolved config (with overrides)"),
    "conformance": ("uq4r.cli:conformance_main", "hold a plugin module's components to their declarations"),
    "check-parity": ("uq4r.apps.parity:main", "compare our backbone with a reference parity fixture"),
    "train": ("uq4r.lit.train:main", "train a model from a config"),
    "quickstart": ("uq4r.apps.quickstart:main", "train the tiny model on synthetic data, evaluate, write pictures"),
    "eval": ("uq4r.eval.cli:main", "evaluate a checkpoint (WorldTrack, camera, video depth)"),
    "sweep": ("uq4r.sweep:main", "run an ablation grid and collect a results table"),
    "compare": ("uq4r.sweep.compare:main", "config, provenance and metric differences of runs or sweep variants"),
    "predict": ("uq4r.predict:main", "predict cameras, depth, tracks, flow and motion masks for a video"),
    "view": ("uq4r.apps.viewer:main", "open a 3D viewer on a predict output folder"),
}


def _resolve(target: str) -> Callable[[list[str]], int]:
    mod, fn = target.split(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except ModuleNotFoundError as err:
        raise SystemExit(f"this sub-command is unavailable: {err}") from err


def _one_line_warnings(message, category, filename, lineno, line=None) -> str:
    return f"uq4r: warning: {' '.join(str(message).split())}\n"


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``uq4r [--debug] <command> ...``; returns the exit code (2: user error, one line on stderr)."""
    import os

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--debug"]:
        os.environ["UQ4R_DEBUG"] = "1"  # sub-commands (and their subprocesses) re-raise user errors
        argv = argv[1:]
    if not argv or argv[0] in ("-h", "--help"):
        lines = ["usage: uq4r [--debug] <command> [args]", "", "commands:"]
        lines += [f"  {n:<14} {h}" for n, (_, h) in SUBCOMMANDS.items()]
        lines += ["", "--debug (or UQ4R_DEBUG=1): full tracebacks instead of one-line errors"]
        print("\n".join(lines))
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd not in SUBCOMMANDS:
        import difflib

        close = difflib.get_close_matches(cmd, list(SUBCOMMANDS), n=1)
        hint = f" Did you mean '{close[0]}'?" if close else ""
        print(f"uq4r: unknown command '{cmd}'.{hint} Commands: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    import warnings

    import uq4r
    from uq4r.errors import debug_enabled, run_cli

    uq4r.register_components()  # the console script skipped it so that --help stays fast
    previous = warnings.formatwarning
    if not debug_enabled():
        warnings.formatwarning = _one_line_warnings
    try:
        return run_cli(f"uq4r {cmd}", lambda: _resolve(SUBCOMMANDS[cmd][0])(rest))
    finally:
        warnings.formatwarning = previous  # main() may run inside another program (tests)


def demo_main(argv: list[str]) -> int:
    """``uq4r demo``: the tiny model end to end on a generated clip (no training)."""
    import time

    import torch

    from uq4r.factory import create_model

    p = argparse.ArgumentParser(prog="uq4r demo", description=demo_main.__doc__)
    p.add_argument("--config", default="uq4r_tiny")
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--size", type=int, nargs=2, default=(112, 112), metavar=("H", "W"))
    p.add_argument("--queries", type=int, default=2048)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    model = create_model(a.config, **_model_overrides(a.overrides)).eval()
    H, W = a.size
    images = _demo_clip(a.views, H, W, a.seed)
    with torch.no_grad():
        t0 = time.perf_counter()
        enc = model.encode(images)
        t1 = time.perf_counter()
        Q = a.queries
        uv = torch.rand(1, Q, 2) * 2 - 1
        s = torch.randint(0, a.views, (1, Q))
        t = torch.randint(0, a.views, (1, Q))
        out = model.query(enc, uv, s, t)
        t2 = time.perf_counter()
        dense = model.query_dense(enc, s=0, t=a.views - 1, stride=2)
        t3 = time.perf_counter()
    w2c, K = enc.camera_matrices() if enc.cameras else (None, None)
    print(f"uq4r demo: config={a.config} params={model.num_parameters():,}")
    print(f"clip: 1 x {a.views} views x {H}x{W}; encode {1e3 * (t1 - t0):.1f} ms")
    print(f"sparse: {Q} queries with mixed (s, t) in {1e3 * (t2 - t1):.1f} ms")
    for name, v in out.items():
        if name in ("point", "flow", "corr", "depth", "point_conf", "depth_conf", "corr_conf"):
            print(f"  {name:<11} {str(tuple(v.shape)):<16} finite={bool(torch.isfinite(v).all())}")
    grid = tuple(dense.point.shape[1:3]) if dense.point is not None else "(no point head)"
    print(f"dense: s=0 -> t={a.views - 1} stride 2 grid {grid} in {1e3 * (t3 - t2):.1f} ms")
    if w2c is not None and K is not None:
        print(f"cameras: world-to-camera extrinsics {tuple(w2c.shape)}, intrinsics {tuple(K.shape)}")
    print("(untrained weights: run `uq4r quickstart` to train the tiny model)")
    return 0


def _model_overrides(overrides: list[str]) -> dict[str, object]:
    """``["dim=32", "model.decoder.num_blocks=1"]`` -> {"dim": 32, "decoder.num_blocks": 1}: values parsed as YAML."""
    from omegaconf import OmegaConf

    from uq4r.errors import UserError

    out: dict[str, object] = {}
    for o in overrides:
        key, sep, value = o.partition("=")
        if not sep or not key.strip():
            raise UserError(f"override '{o}' is not of the form key=value")
        key = key.strip()
        key = key[len("model.") :] if key.startswith("model.") else key
        out[key] = OmegaConf.from_dotlist([f"_={value}"]).get("_")  # "32" -> 32, "[1,2]" -> [1, 2], as `uq4r train`
    return out


def _demo_clip(T: int, H: int, W: int, seed: int):
    """A clip (1, T, 3, H, W) from the synthetic data generator; a UserError names what it cannot render."""
    from uq4r.errors import UserError
    from uq4r.registry import DATASETS

    if T < 1 or H < 1 or W < 1:
        raise UserError(f"uq4r demo needs --views >= 1 and a positive --size, got {T} views of {H} x {W}")
    try:
        ds = DATASETS.build(
            {"name": "synthetic", "num_clips": 1, "num_views": T, "height": H, "width": W, "seed": seed}
        )
        return ds[0]["images"][None]
    except (KeyError, TypeError, ValueError) as err:
        # no silent stand-in: a demo on noise would look like a working model on a broken generator
        raise UserError(f"uq4r demo: the synthetic generator cannot make a {T}-view {H} x {W} clip: {err}") from err


def _plugin_arguments(p: argparse.ArgumentParser) -> None:
    """``--imports MOD`` (repeatable, or comma-separated): plugin modules to load before listing."""
    p.add_argument(
        "--imports",
        action="append",
        default=[],
        metavar="MOD",
        help="plugin module(s) to import first, as a config's imports: (repeatable or comma-separated; searched "
        "in the current folder and PYTHONPATH); modules of the 'uq4r.plugins' entry-point group load always",
    )


def _load_plugins(imports: list[str]) -> None:
    """Register the built-in components, the ``uq4r.plugins`` entry points and ``imports`` (cwd first)."""
    import os

    import uq4r
    from uq4r.registry import import_modules, load_entry_point_plugins

    uq4r.register_components()
    load_entry_point_plugins()
    mods = [m.strip() for item in imports for m in item.split(",") if m.strip()]
    import_modules(mods, search=[os.getcwd()], source="--imports")


def list_main(argv: list[str]) -> int:
    """``uq4r list [ROLE | GLOB] [--imports MOD] [--json]``: registered components per role and shipped configs."""
    import json

    from uq4r.config import list_configs
    from uq4r.registry import ALL_REGISTRIES, role_of

    roles = ", ".join(ALL_REGISTRIES)
    p = argparse.ArgumentParser(
        prog="uq4r list",
        description="List registered components and shipped configs. A ROLE shows that role's components with "
        "one line each; any other word is a glob on names over every role (e.g. 'flow*').",
        epilog=f"roles: {roles}, configs",
    )
    p.add_argument("what", nargs="?", default="*", metavar="ROLE|GLOB", help=f"a role ({roles}, configs) or a glob")
    _plugin_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON: {role: {name: description}}")
    a = p.parse_args(argv)
    _load_plugins(a.imports)
    role = "configs" if a.what.strip().lower() in ("configs", "config") else role_of(a.what)
    pattern = "*" if role else a.what
    regs = {role: ALL_REGISTRIES[role]} if role in ALL_REGISTRIES else ({} if role else ALL_REGISTRIES)
    table = {k: {n: reg.entry(n).description for n in reg.list(pattern)} for k, reg in regs.items()}
    if role in (None, "configs"):
        table["configs"] = {n: "" for n in list_configs(pattern)}
    if a.json:
        print(json.dumps(table, indent=2))
        return 0
    if role:  # one role: a line per component, with its one-line description
        width = max((len(n) for n in table[role]), default=0)
        for n, d in table[role].items():
            print(f"{n:<{width}}  {d}".rstrip())
        if not table[role]:
            print(f"(no {role} registered)")
        return 0
    for kind, names in table.items():
        if names or pattern == "*":  # a glob shows only the roles it matches in
            print(f"{kind}: {', '.join(names) or '-'}")
    if not any(table.values()):
        print(f"uq4r list: nothing matches '{a.what}' (roles: {roles}, configs)", file=sys.stderr)
    return 0


def describe_main(argv: list[str]) -> int:
    """``uq4r describe NAME [--role ROLE] [--imports MOD] [--json]``: arguments, declared inputs and outputs."""
    import json

    from uq4r.registry import ALL_REGISTRIES, describe

    p = argparse.ArgumentParser(
        prog="uq4r describe",
        description="Describe one registered component: its constructor arguments with defaults, the inputs it "
        "declares (a head's features, a loss's model outputs and batch keys, ...) and its outputs, with the "
        "shapes of one example call built from its test config.",
    )
    p.add_argument("name", help="a registered name (`uq4r list` shows them)")
    p.add_argument("--role", default=None, help=f"only this role ({', '.join(ALL_REGISTRIES)})")
    _plugin_arguments(p)
    p.add_argument("--json", action="store_true", help="print the card as JSON")
    a = p.parse_args(argv)
    _load_plugins(a.imports)
    card = describe(a.name, a.role)
    if a.json:
        print(json.dumps(card, indent=2, default=str))
        return 0
    lines = [f"{card['name']} ({card['role']}: {card['module']})", f"  {card['doc']}" if card["doc"] else ""]
    lines.append("arguments (default):")
    lines += [f"  {k} = {v!r}" if v != "<required>" else f"  {k} (required)" for k, v in card["arguments"].items()]
    lines.append(f"test config: {card['test_config']}")
    if card["aliases"]:
        lines.append(f"former names: {', '.join(card['aliases'])}")
    for part in ("inputs", "outputs"):
        lines.append(f"{part}:")
        lines += [f"  {k}: {v}" for k, v in card[part].items()] or ["  -"]
    if card.get("note"):
        lines.append(f"note: {card['note']}")
    print("\n".join(line for line in lines if line))
    return 0


def conformance_main(argv: list[str]) -> int:
    """``uq4r conformance MODULE [...]``: tests/test_conformance.py on the components MODULE registers -> pytest's code."""
    import os
    from pathlib import Path

    from uq4r.errors import UserError
    from uq4r.registry import ALL_REGISTRIES

    p = argparse.ArgumentParser(
        prog="uq4r conformance",
        description="Run the conformance suite (tests/test_conformance.py of a source checkout) on the components "
        "that plugin modules register: heads return what they declare, losses read what they declare (on a model "
        "built with the heads they need), metrics declare their direction and are reported by evaluation.",
    )
    p.add_argument("modules", nargs="+", metavar="MODULE", help="plugin module(s), searched in the current folder too")
    p.add_argument("--all", action="store_true", help="run the whole suite, not only the plugin's components")
    a = p.parse_args(argv)
    suite = Path(__file__).resolve().parents[1] / "tests" / "test_conformance.py"
    if not suite.is_file():
        raise UserError(f"uq4r conformance needs a source checkout (pip install -e .): {suite} does not exist")
    _load_plugins(a.modules)
    mods = tuple(m.strip() for item in a.modules for m in item.split(",") if m.strip())

    def defined_in(obj: object) -> bool:
        where = str(getattr(obj, "__module__", ""))
        return any(where == m or where.startswith(m + ".") for m in mods)

    added = sorted({n for reg in ALL_REGISTRIES.values() for n in reg.list() if defined_in(reg.get(n))})
    if not added and not a.all:
        raise UserError(f"module(s) {a.modules} register no component (nothing to check); or pass --all")
    import pytest

    os.environ["PYTHONPATH"] = os.pathsep.join([os.getcwd(), *filter(None, [os.environ.get("PYTHONPATH")])])
    args = [str(suite), "-q", "-p", "no:xdist", "-p", "no:cacheprovider", "-o", "addopts=", "-W", "ignore"]
    args += [f"--uq4r-plugin={m}" for m in a.modules]
    if not a.all:
        args += ["-k", " or ".join(added)]
    print(f"uq4r conformance: {', '.join(added) or 'all'}", flush=True)
    return int(pytest.main(args))


def config_main(argv: list[str]) -> int:
    """``uq4r config NAME_OR_PATH [key=value ...]``: print the resolved YAML (plugins of its imports: loaded)."""
    from uq4r.config import list_configs, load_config, to_yaml

    p = argparse.ArgumentParser(
        prog="uq4r config",
        description="Print a config resolved: _base_ composed, key=value overrides applied and checked, the "
        "modules of its imports: loaded (searched beside the YAML file too).",
        epilog=f"shipped configs: {', '.join(list_configs())}",
    )
    p.add_argument("config", help="a shipped config name (`uq4r list configs`) or a YAML path")
    p.add_argument("overrides", nargs="*", help="key=value overrides, e.g. model.heads.flow.param.name=cartesian")
    a = p.parse_args(argv)
    print(to_yaml(load_config(a.config, a.overrides)), end="")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
