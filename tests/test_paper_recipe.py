"""The paper's recipe rehearsed at toy size: paper_mixture over every shipped reader, published weights, resume, eval.

Data sets are written by the exporters in each reader's on-disk format; the backbone
checkpoints are written in DA3's (``model.backbone.pretrained.*``) and VGGT's
(``aggregator.*`` / ``camera_head.*``) published key layouts. Everything goes through the
``uq4r`` command line, as on the cluster (docs/paper_recipe.md has the full-size commands).
"""

from __future__ import annotations

import re

import pytest
import torch
from safetensors.torch import load_file, save_file

from uq4r.cli import main as uq4r
from uq4r.config import load_config
from uq4r.data import format_writers as exporters
from uq4r.factory import create_model
from uq4r.io.checkpoint import model_state_dict, read_checkpoint

# the tiny model and CPU settings on top of paper_mixture; the roots come from the command line
TINY_YAML = """\
_base_: data/paper_mixture
name: paper_rehearsal
model:
  dim: 32
  backbone: {name: da3_tiny, embed_dim: 24, depth: 4, num_heads: 2, out_layers: [0, 1, 2, 3], alt_start: 2}
  decoder: {num_blocks: 1, num_heads: 2}
  camera_head: {trunk_depth: 1, num_heads: 2}
data:
  num_workers: 0
  val: null
train:
  max_steps: 1
  precision: "32"
  accelerator: cpu
  warmup_steps: 1
  checkpoint_every: 1
  log_every: 1
  limit_val_batches: 0
"""
VGGT_BACKBONE = "model.backbone={name: vggt_tiny, img_size: 28, depth: 2, out_layers: [0, 0, 1, 1]}"
# paper_mixture's members, then the other shipped readers as extra members
MEMBERS = {
    "pointodyssey": "pointodyssey",
    "cotracker3_kubric": "kubric",
    "dynamic_replica": "dynamic_replica",
    "hypersim": "hypersim",
    "vkitti2": "vkitti2",
    "tapvid3d": "tapvid3d",
    "sintel": "sintel",
    "folder": "folder",
}
EXPORT = {
    "pointodyssey": exporters.export_pointodyssey,
    "kubric": exporters.export_kubric,
    "dynamic_replica": exporters.export_dynamic_replica,
    "hypersim": exporters.export_hypersim,
    "vkitti2": exporters.export_vkitti2,
    "tapvid3d": exporters.export_tapvid3d,
    "sintel": exporters.export_sintel,
    "folder": exporters.export_folder,
}


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> dict:
    """Toy roots in every reader's format, the config file, and DA3- / VGGT-layout weight files."""
    root = tmp_path_factory.mktemp("recipe")
    args = []
    for i, (key, fmt) in enumerate(MEMBERS.items()):
        EXPORT[fmt](
            exporters.synthetic_raw_clip(seed=10 + i, num_views=4, height=28, width=28, num_tracks=48), root / fmt
        )
        node = f"data.train.datasets.{key}"
        # hypersim / vkitti2: declared null in paper_mixture (a user names their root); the others: added
        if key in ("hypersim", "vkitti2", "tapvid3d", "sintel", "folder"):
            args.append(f"{node}={{name: {fmt}, root: {root / fmt}}}")
        else:
            args.append(f"{node}.root={root / fmt}")
        args += [f"{node}.max_side=28", f"{node}.num_views=3", f"{node}.num_queries=64"]
    cfg_path = root / "rehearsal.yaml"
    cfg_path.write_text(TINY_YAML)
    model = create_model(load_config(str(cfg_path), args))
    da3 = {f"model.backbone.pretrained.{k}": v + 0.25 for k, v in model.backbone.state_dict().items()}
    da3["model.head.scratch.output_conv.weight"] = torch.zeros(4, 4)  # DA3's own heads: skipped by the prefix
    save_file(da3, str(root / "da3_tiny.safetensors"))
    vm = create_model(load_config(str(cfg_path), args + [VGGT_BACKBONE]))
    vggt = {f"aggregator.{k}": v + 0.25 for k, v in vm.backbone.state_dict().items()}
    vggt.update({f"camera_head.{k}": v - 0.25 for k, v in vm.camera_head.state_dict().items()})
    vggt["track_head.fnet.conv.weight"] = torch.zeros(2, 2)
    torch.save(vggt, root / "vggt_tiny.pt")
    return {
        "root": root,
        "config": str(cfg_path),
        "args": args,
        "da3": root / "da3_tiny.safetensors",
        "vggt": root / "vggt_tiny.pt",
    }


def test_dry_run_builds_every_member_and_checks_weights(toy, capsys):
    rc = uq4r(["train", toy["config"], *toy["args"], f"model.backbone.weights={toy['da3']}", "--dry-run"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    for key in MEMBERS:
        assert f"  {key}" in out and "images 3x3x28x28, 64 queries" in out
    assert "da3_tiny.safetensors (da3 layout)" in out and "1 skipped by the prefix filter" in out
    assert "backbone   lr 1e-05" in out and "new        lr 0.0001" in out  # the paper's 0.1x backbone group
    # paper_mixture's weights, normalized over the members present (extra members weigh 1.0)
    # 0.4 / (0.4 + 1 + 1 + 0.1 + 1/15 + 3 x 1.0) = 0.072; hypersim 0.1 / 5.567, vkitti2 (1/15) / 5.567
    assert "pointodyssey       p=0.072" in out
    assert "hypersim           p=0.018" in out and "vkitti2            p=0.012" in out


def test_dry_run_names_a_reader_typo_and_a_wrong_weights_file(toy, capsys):
    rc = uq4r(["train", toy["config"], *toy["args"], "data.train.datasets.sintel.max_sid=28", "--dry-run"])
    err = capsys.readouterr().err
    assert rc == 2 and "data.train.datasets.sintel" in err and "max_sid" in err
    rc = uq4r(["train", toy["config"], *toy["args"], f"model.backbone.weights={toy['vggt']}", "--dry-run"])
    err = capsys.readouterr().err
    assert rc == 2 and "missing keys" in err and "detected vggt layout" in err and "frame_blocks.0.attn" in err


@pytest.mark.slow
def test_one_step_from_da3_weights_resume_and_eval_tables(toy, capsys):
    run = toy["root"] / "run_da3"
    base = [
        "train",
        toy["config"],
        *toy["args"],
        f"model.backbone.weights={toy['da3']}",
        "--out",
        str(run),
        "--no-progress",
    ]
    assert uq4r(base) == 0
    assert "(da3 layout): " in capsys.readouterr().err
    ckpt = read_checkpoint(run / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 1
    published = load_file(str(toy["da3"]))
    sd = model_state_dict(ckpt)
    # one AdamW step at the backbone's lr (1e-5) moves each weight by about 1e-5: it started from the file
    for k in ("pos_embed", "blocks.3.mlp.w12.weight", "camera_token"):
        torch.testing.assert_close(sd[f"backbone.{k}"], published[f"model.backbone.pretrained.{k}"], atol=1e-4, rtol=0)
    assert uq4r([*base, "train.max_steps=2", "--resume"]) == 0
    assert read_checkpoint(run / "checkpoints" / "last.ckpt")["global_step"] == 2
    capsys.readouterr()
    rc = uq4r(
        [
            "eval",
            "--checkpoint",
            str(run / "checkpoints" / "last.ckpt"),
            "--num-clips",
            "1",
            "--views",
            "3",
            "--size",
            "28",
            "28",
            "--num-tracks",
            "16",
            "--max-targets",
            "4",
            "--out",
            str(toy["root"] / "eval"),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "WorldTrack scene flow" in out and "WorldTrack dynamic-point tracking" in out and "| trained |" in out


@pytest.mark.slow
def test_one_step_from_vggt_weights_with_a_frozen_backbone(toy, capsys):
    run = toy["root"] / "run_vggt"
    rc = uq4r(
        [
            "train",
            toy["config"],
            *toy["args"],
            VGGT_BACKBONE,
            f"model.backbone.weights={toy['vggt']}",
            f"model.camera_head.weights={toy['vggt']}",
            "train.freeze_backbone=true",
            "--out",
            str(run),
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "model.camera_head.weights: vggt_tiny.pt (vggt layout)" in err and "backbone frozen" in err
    sd = model_state_dict(read_checkpoint(run / "checkpoints" / "last.ckpt"))
    published = torch.load(toy["vggt"], weights_only=True)
    for k, v in sd.items():
        if k.startswith("backbone."):  # frozen: exactly the file's values after a step
            assert torch.equal(v, published[f"aggregator.{k[len('backbone.') :]}"]), k
    moved = [k for k, v in sd.items() if k.startswith("camera_head.") and not torch.equal(v, published[k])]
    assert moved, "the camera head should train"


@pytest.mark.slow
def test_paper_config_dry_run_on_cpu_without_data(capsys):
    """The full-size paper model builds on the meta device; without data roots it trains on the generator."""
    assert uq4r(["train", "uq4r_paper", "--dry-run"]) == 0
    out = capsys.readouterr().out
    counts = {m[1]: int(m[2].replace(",", "")) for m in re.finditer(r"^  (backbone|decoder) +([\d,]+) /", out, re.M)}
    assert counts["backbone"] > 1_000_000_000  # DA3-Giant: ~1.1 B parameters
    assert 1_000_000 < counts["decoder"] < counts["backbone"]
    assert "synthetic          p=1.000" in out and "images" in out and "dry run OK" in out
