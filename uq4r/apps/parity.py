"""``uq4r check-parity FIXTURE.pt``: prove that our backbones reproduce a reference implementation.

A parity fixture (see ``shared/fixtures/README.md``) stores a reference ``config``, its
``state_dict`` (reference key names), the input ``images`` and the reference outputs.
We build our module from the config, load the weights strictly, run the images and
report the max absolute difference of every stored output. Two formats are recognised:

* VGGT (``aggregated_tokens`` / ``pose_enc_list`` present): ``run_vggt_fixture`` (below);
* DA3 (``outputs`` and optional ``outputs_<strategy>`` dicts): ``uq4r.apps.parity.run_da3_fixture``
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
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = [
    "load_fixture",
    "detect_format",
    "flatten_outputs",
    "compare_outputs",
    "check_parity",
    "main",
    "build_vggt_pair",
    "run_vggt_fixture",
    "make_vggt_fixture",
    "da3_config_from_reference",
    "run_da3_fixture",
]

VGGT_OUTPUT_KEYS = ("aggregated_tokens", "patch_start_idx", "pose_enc_list", "extrinsic_last")


def load_fixture(path: str | os.PathLike) -> dict[str, Any]:
    """Read a parity fixture (torch file, ``weights_only``) into a dict; clear errors for bad files."""
    from uq4r.io.torch_files import load_torch_file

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
        ref = {}
        for key in VGGT_OUTPUT_KEYS:
            if key in fixture:
                ref.update(flatten_outputs(fixture[key], key))
        diffs, notes = compare_outputs(run_vggt_fixture(fixture), ref)
        for key in VGGT_OUTPUT_KEYS:  # a reference that is not there proves nothing: it fails
            if key not in fixture:
                diffs[key], notes[key] = math.inf, "reference output missing from the fixture"
        return diffs, notes
    diffs, notes = {}, {}  # typed by the vggt branch's compare_outputs above
    for variant in _da3_variants(fixture):
        ours = run_da3_fixture(fixture, variant)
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


# ----------------------------------------------------------------------------- VGGT fixtures
def build_vggt_pair(config: Mapping[str, Any]) -> tuple[Any, Any, int]:
    """Reference fixture ``config`` -> (aggregator, camera head, num_iterations), freshly initialised."""
    from uq4r.backbones.vggt import VGGTAggregator
    from uq4r.heads.camera import CameraHead

    for key in ("aggregator", "camera_head"):
        if key not in config:
            raise KeyError(f"VGGT fixture config lacks '{key}' (has {sorted(config)})")
    agg = VGGTAggregator(**{**dict(config["aggregator"]), "out_layers": None})
    head_kw = dict(config["camera_head"])
    iters = int(config.get("camera_head_num_iterations", head_kw.pop("num_iterations", 4)))
    head = CameraHead(**head_kw, num_iterations=iters)
    return agg, head, iters


def _vggt_sd_split(sd: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    from uq4r.io.weights import strip_prefix

    return strip_prefix(sd, "aggregator."), strip_prefix(sd, "camera_head.")


def run_vggt_fixture(fixture: Mapping[str, Any]) -> dict[str, Tensor]:
    """Build our modules from a VGGT fixture, load its ``state_dict`` strictly and run its ``images``.

    Returns flattened outputs: ``aggregated_tokens.<i>`` (B, S, P, 2C), ``patch_start_idx``
    (scalar), ``pose_enc_list.<i>`` (B, S, 9) and ``extrinsic_last`` (B, S, 3, 4).
    """
    from uq4r.geometry import quaternion_xyzw_to_matrix
    from uq4r.io.state_dict import check_state_dict

    for key in ("config", "state_dict", "images"):
        if key not in fixture:
            raise KeyError(f"VGGT fixture lacks '{key}' (has {sorted(fixture)})")
    agg, head, _ = build_vggt_pair(fixture["config"])
    sd_agg, sd_head = _vggt_sd_split(fixture["state_dict"])
    extra = sorted(k for k in fixture["state_dict"] if not k.startswith(("aggregator.", "camera_head.")))
    if extra:
        raise KeyError(f"VGGT fixture state_dict has keys outside aggregator./camera_head.: {extra[:10]}")
    check_state_dict(agg, sd_agg, "fixture state_dict (aggregator.*)")
    check_state_dict(head, sd_head, "fixture state_dict (camera_head.*)")
    agg.load_state_dict(sd_agg, strict=True)
    head.load_state_dict(sd_head, strict=True)
    agg.eval()
    head.eval()
    images = fixture["images"].float()
    with torch.no_grad():
        tokens, psi = agg.forward_reference(images)
        poses = head(tokens[-1][:, :, 0])
    out: dict[str, Tensor] = {f"aggregated_tokens.{i}": t for i, t in enumerate(tokens)}
    out["patch_start_idx"] = torch.tensor(psi)
    out.update({f"pose_enc_list.{i}": p for i, p in enumerate(poses)})
    last = poses[-1]
    R = quaternion_xyzw_to_matrix(last[..., 3:7])
    out["extrinsic_last"] = torch.cat([R, last[..., :3, None]], dim=-1)
    return out


def make_vggt_fixture(config: Mapping[str, Any], images: Tensor, seed: int = 0, perturb: float = 0.1) -> dict[str, Any]:
    """A VGGT-format fixture from our own modules with random weights (tests other sizes/shapes).

    Parameters are initialised from ``seed`` then perturbed by ``perturb`` * N(0, 1) so that
    every parameter (LayerScale, norms, special tokens) influences the outputs.
    """
    torch.manual_seed(seed)
    agg, head, _ = build_vggt_pair(config)
    with torch.no_grad():
        for p in list(agg.parameters()) + list(head.parameters()):
            p.add_(perturb * torch.randn_like(p))
    sd = {f"aggregator.{k}": v.clone() for k, v in agg.state_dict().items()}
    sd.update({f"camera_head.{k}": v.clone() for k, v in head.state_dict().items()})
    fixture: dict[str, Any] = {"config": dict(config), "state_dict": sd, "images": images}
    outs = run_vggt_fixture(fixture)
    fixture["aggregated_tokens"] = [outs[f"aggregated_tokens.{i}"] for i in range(agg.depth)]
    fixture["patch_start_idx"] = int(outs["patch_start_idx"])
    n = sum(1 for k in outs if k.startswith("pose_enc_list."))
    fixture["pose_enc_list"] = [outs[f"pose_enc_list.{i}"] for i in range(n)]
    fixture["extrinsic_last"] = outs["extrinsic_last"]
    return fixture


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


# ----------------------------------------------------------------------------- DA3
def da3_config_from_reference(cfg: Mapping[str, Any], out_layers: Sequence[int]) -> dict[str, Any]:
    """DA3 ``DinoVisionTransformer`` kwargs (as stored in a parity fixture) -> DA3ViT kwargs."""
    if int(cfg.get("num_register_tokens", 0)) != 0:
        raise ValueError(f"DA3ViT has no register tokens; the reference config asks for {cfg['num_register_tokens']}")
    if int(cfg.get("in_chans", 3)) != 3:
        raise ValueError(f"DA3ViT takes RGB input; the reference config has in_chans={cfg['in_chans']}")
    if int(cfg.get("alt_start", -1)) < 0:
        raise ValueError("DA3ViT always alternates per-view/joint attention; reference alt_start is -1")
    ffn = str(cfg.get("ffn_layer", "mlp"))
    if ffn not in ("mlp", "swiglu", "swiglufused"):
        raise ValueError(f"unsupported reference ffn_layer {ffn!r}")
    depth = int(cfg["depth"])

    def start(key: str) -> int:
        v = int(cfg.get(key, -1))
        return depth if v < 0 else v  # -1 = off in DA3

    return dict(
        embed_dim=int(cfg["embed_dim"]),
        depth=depth,
        num_heads=int(cfg["num_heads"]),
        mlp_ratio=float(cfg.get("mlp_ratio", 4.0)),
        ffn_layer="mlp" if ffn == "mlp" else "swiglu",
        patch_size=int(cfg.get("patch_size", 14)),
        img_size=int(cfg.get("img_size", 518)),
        out_layers=tuple(int(i) for i in out_layers),
        alt_start=int(cfg["alt_start"]),
        qknorm_start=start("qknorm_start"),
        rope_start=start("rope_start"),
        rope_freq=float(cfg.get("rope_freq", 100)),
        init_values=cfg.get("init_values", 1.0),
        qkv_bias=bool(cfg.get("qkv_bias", True)),
        proj_bias=bool(cfg.get("proj_bias", True)),
        ffn_bias=bool(cfg.get("ffn_bias", True)),
        cat_token=bool(cfg.get("cat_token", True)),
        interpolate_offset=float(cfg.get("interpolate_offset", 0.1)),
        interpolate_antialias=bool(cfg.get("interpolate_antialias", False)),
    )


def run_da3_fixture(fixture: Mapping[str, Any], variant: str = "outputs") -> dict[str, Tensor]:
    """Run our DA3ViT on a DA3 parity fixture; returns "feats.k" (B, T, N, C_out), "camera_tokens.k" (B, T, C_out).

    ``variant`` names the fixture entry to reproduce: ``"outputs"`` (view 0 is the
    reference) or ``"outputs_<strategy>"`` (DA3's automatic reordering, e.g.
    ``"outputs_saddle_balanced"``), which also returns "ref_view_index" (B,).
    ``fixture["images"]`` is already normalized, so normalization is skipped.
    """
    from uq4r.backbones.da3 import REF_VIEW_STRATEGIES, DA3ViT, checkpoint_filter_fn

    for key in ("config", "out_layers", "state_dict", "images"):
        if key not in fixture:
            raise KeyError(f"DA3 parity fixture lacks '{key}' (has {sorted(fixture)})")
    if variant == "outputs":
        strategy = "first"
    elif variant.startswith("outputs_") and variant[len("outputs_") :] in REF_VIEW_STRATEGIES:
        strategy = variant[len("outputs_") :]
    else:
        raise KeyError(
            f"unknown DA3 fixture variant {variant!r}; use 'outputs' or one of "
            f"{['outputs_' + s for s in REF_VIEW_STRATEGIES]}"
        )
    images = fixture["images"]
    if not isinstance(images, Tensor) or images.ndim != 5:
        raise ValueError(
            f"fixture images must be a (B, T, 3, H, W) tensor, got {getattr(images, 'shape', type(images))}"
        )
    kwargs = da3_config_from_reference(fixture["config"], fixture["out_layers"])
    model = DA3ViT(**kwargs, ref_view_strategy=strategy)
    model.load_state_dict(checkpoint_filter_fn(fixture["state_dict"]), strict=True)
    model.eval()
    with torch.no_grad():
        out = model.forward_tokens(images.float(), strategy)
    result: dict[str, Tensor] = {}
    for k, (f, c) in enumerate(zip(out.feats, out.cameras)):
        result[f"feats.{k}"] = f
        result[f"camera_tokens.{k}"] = c
    if strategy != "first":
        result["ref_view_index"] = out.ref_view
    return result
