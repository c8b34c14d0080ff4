"""``uq4r check-parity FIXTURE.pt``: prove that our backbones reproduce a reference implementation.

A parity fixture (see ``shared/fixtures/README.md``) stores a reference ``config``, its
``state_dict`` (reference key names), the input ``images`` and the reference outputs.
We build our module from the config, load the weights strictly, run the images and
report the max absolute difference of every stored output. Two formats are recognised:

* VGGT (``aggregated_tokens`` / ``pose_enc_list`` present): ``uq4r.backbones.vggt.run_fixture``;
* DA3 (``outputs`` and optional ``outputs_<strategy>`` dicts): ``uq4r.backbones.da3.run_fixture``
  once per stored variant; names are prefixed with the variant (``outputs/feats.0``).

A stored output that we do not produce, or produce with another shape, counts as an
infinite difference (so it fails), never as silently skipped; so does a VGGT reference output
(``VGGT_OUTPUT_KEYS``) missing from the fixture.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Any, Mapping

import torch
from torch import Tensor

__all__ = ["load_fixture", "detect_format", "flatten_outputs", "compare_outputs", "check_parity", "main"]

VGGT_OUTPUT_KEYS = ("aggregated_tokens", "patch_start_idx", "pose_enc_list", "extrinsic_last")


def load_fixture(path: str | os.PathLike) -> dict[str, Any]:
    """Read a parity fixture (torch file, ``weights_only``) into a dict; clear errors for bad files."""
    from uq4r.checkpoint import load_torch_file

    fixture = load_torch_file(path, "parity fixture")
    if not isinstance(fixture, Mapping):
        raise ValueError(f"parity fixture {path} must hold a dict, got {type(fixture).__name__}")
    return dict(fixture)


def detect_format(fixture: Mapping[str, Any]) -> str:
    """'vggt' or 'da3' from the fixture's keys; ValueError for anything else."""
    if "state_dict" not in fixture or "images" not in fixture or "config" not in fixture:
        raise ValueError(f"not a parity fixture: needs config, state_dict and images (has {sorted(fixture)})")
    if any(k in fixture for k in ("aggregated_tokens", "pose_enc_list")):
        return "vggt"
    if isinstance(fixture.get("outputs"), Mapping):
        return "da3"
    raise ValueError(f"unknown parity fixture format (keys {sorted(fixture)}); expected VGGT or DA3 outputs")


def _flatten(name: str, value: Any, out: dict[str, Tensor]) -> None:
    if isinstance(value, Tensor):
        out[name] = value
    elif isinstance(value, (int, float, bool)):
        out[name] = torch.tensor(value)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _flatten(f"{name}.{i}", v, out)
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _flatten(f"{name}.{k}" if name else str(k), v, out)
    else:
        raise ValueError(f"stored output '{name}' has unsupported type {type(value).__name__}")


def flatten_outputs(value: Any, prefix: str = "") -> dict[str, Tensor]:
    """Nested lists/dicts of tensors -> {"a.0": tensor, ...} (the names run_fixture returns)."""
    out: dict[str, Tensor] = {}
    _flatten(prefix, value, out)
    return out


def _da3_variants(fixture: Mapping[str, Any]) -> list[str]:
    return [k for k in fixture if k.startswith("outputs") and isinstance(fixture[k], Mapping)]


def compare_outputs(ours: Mapping[str, Tensor], ref: Mapping[str, Tensor]) -> tuple[dict[str, float], dict[str, str]]:
    """Max abs difference per reference name (inf if missing / wrong shape) and a note per failure."""
    diffs: dict[str, float] = {}
    notes: dict[str, str] = {}
    for name, r in ref.items():
        if name not in ours:
            diffs[name], notes[name] = math.inf, "not produced by our module"
            continue
        o = ours[name].detach().cpu()
        if tuple(o.shape) != tuple(r.shape):
            diffs[name], notes[name] = math.inf, f"shape {tuple(o.shape)} vs reference {tuple(r.shape)}"
            continue
        if o.numel() == 0:
            diffs[name] = 0.0
            continue
        d = (o.double() - r.double()).abs()
        diffs[name] = math.inf if not torch.isfinite(d).all() else float(d.max())
        if not math.isfinite(diffs[name]):
            notes[name] = "non-finite values"
    return diffs, notes


def _run(fixture: Mapping[str, Any]) -> tuple[dict[str, float], dict[str, str]]:
    fmt = detect_format(fixture)
    if fmt == "vggt":
        from uq4r.backbones.vggt import run_fixture

        ref = {}
        for key in VGGT_OUTPUT_KEYS:
            if key in fixture:
                ref.update(flatten_outputs(fixture[key], key))
        diffs, notes = compare_outputs(run_fixture(fixture), ref)
        for key in VGGT_OUTPUT_KEYS:  # a reference that is not there proves nothing: it fails
            if key not in fixture:
                diffs[key], notes[key] = math.inf, "reference output missing from the fixture"
        return diffs, notes
    from uq4r.backbones.da3 import run_fixture as da3_run_fixture

    diffs: dict[str, float] = {}
    notes: dict[str, str] = {}
    for variant in _da3_variants(fixture):
        ours = da3_run_fixture(fixture, variant)
        d, n = compare_outputs(ours, flatten_outputs(fixture[variant]))
        diffs.update({f"{variant}/{k}": v for k, v in d.items()})
        notes.update({f"{variant}/{k}": v for k, v in n.items()})
    return diffs, notes


def check_parity(path: str | os.PathLike | Mapping[str, Any], atol: float = 1e-4) -> dict[str, float]:
    """Fixture path (or loaded dict) -> {output name: max abs difference}; ``atol`` is only for main()."""
    fixture = dict(path) if isinstance(path, Mapping) else load_fixture(path)
    return _run(fixture)[0]


def main(argv: list[str] | None = None) -> int:
    """CLI: print a table of max abs differences per output; 0 if all <= atol, else 1."""
    parser = argparse.ArgumentParser(prog="uq4r check-parity", description=__doc__.splitlines()[0])
    parser.add_argument("fixtures", nargs="+", help="parity fixture files (.pt)")
    parser.add_argument("--atol", type=float, default=1e-4, help="max allowed absolute difference (default 1e-4)")
    args = parser.parse_args(argv)
    ok = True
    for path in args.fixtures:
        try:
            fixture = load_fixture(path)
            fmt = detect_format(fixture)
            diffs, notes = _run(fixture)
        except (FileNotFoundError, ValueError, KeyError, RuntimeError) as err:
            print(f"{path}: ERROR {err}", file=sys.stderr)
            ok = False
            continue
        width = max([len(k) for k in diffs] + [6])
        print(f"{path} ({fmt} format, atol {args.atol:g})")
        print(f"  {'output':<{width}}  {'max_abs_diff':>12}  status")
        for name, d in diffs.items():
            status = "ok" if d <= args.atol else "FAIL"
            note = f" ({notes[name]})" if name in notes else ""
            print(f"  {name:<{width}}  {d:>12.3e}  {status}{note}")
        failed = [k for k, d in diffs.items() if not d <= args.atol]
        if not diffs:
            print("  no stored outputs to compare: FAIL")
            failed = ["<none>"]
        print(f"  {'PASS' if not failed else f'FAIL ({len(failed)} of {len(diffs)} outputs above atol)'}")
        ok = ok and not failed
    return 0 if ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
