"""Published weights from config keys: layout detection, strict loading, meta-device checks, freezing."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from uq4r.factory import create_model
from uq4r.io.state_dict import CheckpointError
from uq4r.io.weights import LAYOUTS, detect_layout, load_part_weights, pop_weights, published_weights_skipped
from uq4r.lit.freezing import freeze_backbone

DA3 = {
    "model.backbone": {
        "name": "da3_tiny",
        "embed_dim": 24,
        "depth": 4,
        "num_heads": 2,
        "out_layers": [0, 1, 2, 3],
        "alt_start": 2,
    },
    "model.dim": 32,
    "model.decoder.num_blocks": 1,
}
VGGT = {
    "model.backbone": {"name": "vggt_tiny", "img_size": 28, "depth": 2, "out_layers": [0, 0, 1, 1]},
    "model.dim": 32,
    "model.decoder.num_blocks": 1,
}


def _model(spec: dict, **weights: str):
    cfg = {k[len("model.") :]: v for k, v in spec.items()}
    cfg["backbone"] = dict(cfg["backbone"], **({"weights": weights["backbone"]} if "backbone" in weights else {}))
    if "camera_head" in weights:
        cfg["camera_head"] = {"name": "camera", "trunk_depth": 1, "num_heads": 2, "weights": weights["camera_head"]}
    else:
        cfg["camera_head"] = {"name": "camera", "trunk_depth": 1, "num_heads": 2}
    return create_model("uq4r_tiny", **cfg)


def _published(model, layout: str) -> dict[str, torch.Tensor]:
    """The model's backbone (and camera head) in a published layout, values shifted so a load is visible."""
    bb = {LAYOUTS[layout]["backbone"] + k: v + 0.5 for k, v in model.backbone.state_dict().items()}
    if layout == "da3":  # DA3 releases carry heads and a camera encoder we do not use
        bb["model.head.scratch.output_conv.weight"] = torch.zeros(2, 2)
        bb["model.cam_enc.trunk.0.norm1.weight"] = torch.zeros(4)
    if layout == "vggt":
        bb.update({f"camera_head.{k}": v - 0.25 for k, v in model.camera_head.state_dict().items()})
        bb["point_head.scratch.output_conv.weight"] = torch.zeros(3, 3)
    return bb


def test_detect_layout_from_prefixes(shared_dir):
    da3 = json.loads((shared_dir / "fixtures/da3/da3_giant_state_dict_manifest.json").read_text())
    vggt = json.loads((shared_dir / "fixtures/vggt/vggt_1b_state_dict_manifest.json").read_text())
    bare = json.loads((shared_dir / "fixtures/da3/da3_giant_backbone_manifest.json").read_text())
    assert detect_layout(da3) == "da3"
    assert detect_layout(vggt) == "vggt"
    assert detect_layout(bare) == "bare"
    assert detect_layout(["model.backbone.blocks.0.w", "model.heads.point.w"]) == "uq4r_ckpt"
    assert detect_layout(["backbone.blocks.0.w", "camera_head.trunk.0.w"]) == "uq4r_model"


def test_pop_weights_strips_the_key_and_rejects_non_paths():
    bb, cam, w = pop_weights({"name": "da3_tiny", "weights": "a.pt"}, {"name": "camera", "weights": None})
    assert bb == {"name": "da3_tiny"} and cam == {"name": "camera"} and w == {"backbone": "a.pt"}
    with pytest.raises(TypeError, match="model.backbone.weights must be a file path"):
        pop_weights({"name": "x", "weights": 3}, None)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_da3_layout_loads_at_build_and_logs_counts(tmp_path, capsys, suffix):
    ref = _model(DA3)
    sd = _published(ref, "da3")
    path = tmp_path / f"model{suffix}"
    save_file(sd, str(path)) if suffix == ".safetensors" else torch.save(sd, path)
    model = _model(DA3, backbone=str(path))
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, sd[f"model.backbone.pretrained.{k}"]), k
    n = len(model.backbone.state_dict())
    err = capsys.readouterr().err
    assert f"model{suffix} (da3 layout): {n} keys loaded, 2 skipped" in err
    assert model.published_weights[0].layout == "da3"


def test_vggt_layout_loads_backbone_and_camera_head(tmp_path):
    ref = _model(VGGT)
    sd = _published(ref, "vggt")
    path = tmp_path / "model.pt"
    torch.save(sd, path)
    model = _model(VGGT, backbone=str(path), camera_head=str(path))
    for k, v in model.camera_head.state_dict().items():
        assert torch.equal(v, sd[f"camera_head.{k}"]), k
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, sd[f"aggregator.{k}"]), k
    assert [r.part for r in model.published_weights] == ["backbone", "camera_head"]


def test_own_training_checkpoint_layout(tmp_path):
    ref = _model(DA3)
    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": {f"model.{k}": v + 1 for k, v in ref.state_dict().items()}, "global_step": 3}, path)
    model = _model(DA3, backbone=str(path), camera_head=str(path))
    k = next(iter(model.backbone.state_dict()))
    assert torch.equal(model.backbone.state_dict()[k], ref.backbone.state_dict()[k] + 1)
    assert model.published_weights[0].layout == "uq4r_ckpt"


def test_wrong_file_names_layout_and_keys(tmp_path):
    vggt_file = tmp_path / "vggt.safetensors"
    save_file(_published(_model(VGGT), "vggt"), str(vggt_file))
    with pytest.raises(CheckpointError, match=r"missing keys.*unexpected keys.*detected vggt layout"):
        _model(DA3, backbone=str(vggt_file))
    da3_file = tmp_path / "da3.safetensors"
    save_file(_published(_model(DA3), "da3"), str(da3_file))
    with pytest.raises(CheckpointError, match="da3-layout checkpoint holds no weights for model.camera_head"):
        _model(DA3, camera_head=str(da3_file))
    sd = _published(_model(DA3), "da3")
    sd.pop("model.backbone.pretrained.pos_embed")
    torch.save(sd, tmp_path / "short.pt")
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): \['pos_embed'\].*da3 layout"):
        _model(DA3, backbone=str(tmp_path / "short.pt"))


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_meta_device_checks_shapes_without_loading(tmp_path, suffix):
    path = tmp_path / f"da3{suffix}"
    sd = _published(_model(DA3), "da3")

    def save(d):
        save_file(d, str(path)) if suffix == ".safetensors" else torch.save(d, path)

    save(sd)
    with torch.device("meta"):
        model = _model(DA3, backbone=str(path))
    assert model.published_weights[0].checked_only and model.published_weights[0].loaded == len(sd) - 2
    assert all(p.is_meta for p in model.backbone.parameters())
    sd["model.backbone.pretrained.pos_embed"] = torch.zeros(1, 3, 24)
    save(sd)
    with torch.device("meta"), pytest.raises(CheckpointError, match="wrong shapes.*pos_embed"):
        _model(DA3, backbone=str(path))


def test_skipped_context_builds_without_reading(tmp_path):
    with published_weights_skipped():
        model = _model(DA3, backbone=str(tmp_path / "absent.safetensors"))
    assert model.published_weights == []
    with pytest.raises(FileNotFoundError, match="absent.safetensors"):
        _model(DA3, backbone=str(tmp_path / "absent.safetensors"))


@pytest.mark.parametrize(
    "spec, lists", [(DA3, ["blocks"]), (VGGT, ["frame_blocks", "global_blocks"])], ids=["da3", "vggt"]
)
def test_freeze_backbone_keeps_last_blocks_trainable(spec, lists):
    bb = _model(spec).backbone
    frozen, trainable = freeze_backbone(bb, 1)
    assert frozen + trainable == sum(p.numel() for p in bb.parameters()) and trainable > 0
    for name in lists:
        blocks = getattr(bb, name)
        assert all(p.requires_grad for p in blocks[-1].parameters())
        assert not any(p.requires_grad for p in blocks[0].parameters())
    if hasattr(bb, "norm"):  # DA3's final norm reads the last block's output; VGGT has none
        assert all(p.requires_grad for p in bb.norm.parameters())
    assert freeze_backbone(bb, 0)[1] == 0
    with pytest.raises(ValueError, match="has 2 blocks|has 4 blocks"):
        freeze_backbone(bb, 9)


def test_load_part_weights_on_a_module(tmp_path):
    head = _model(VGGT).camera_head
    torch.save({f"camera_head.{k}": v * 0 for k, v in head.state_dict().items()}, tmp_path / "c.pt")
    report = load_part_weights(head, "camera_head", tmp_path / "c.pt", quiet=True)
    assert report.layout == "vggt" and report.skipped == 0
    assert all(float(v.abs().sum()) == 0 for v in head.state_dict().values())


@pytest.mark.parametrize(
    "config, manifest, parts",
    [
        ("uq4r_paper", "da3/da3_giant_state_dict_manifest.json", ["backbone"]),
        ("uq4r_vggt_1b", "vggt/vggt_1b_state_dict_manifest.json", ["backbone", "camera_head"]),
    ],
    ids=["da3_giant", "vggt_1b"],
)
def test_published_full_size_layouts_fit_the_shipped_configs(shared_dir, config, manifest, parts):
    """The released files' {key: shape} manifests select onto our full-size modules (meta device, no data)."""
    from uq4r.io.state_dict import check_state_dict
    from uq4r.io.weights import select_part

    shapes = json.loads((shared_dir / "fixtures" / manifest).read_text())
    sd = {k: torch.empty(v, device="meta") for k, v in shapes.items()}
    with torch.device("meta"):
        model = create_model(config)
    for part in parts:
        sel, layout, skipped = select_part(sd, part)
        check_state_dict(getattr(model, part), sel, manifest)  # raises naming keys on any mismatch
        assert skipped > 0 and layout == ("da3" if "da3" in manifest else "vggt")
