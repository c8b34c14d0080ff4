"""Strict checkpoint loading of VGGT-layout checkpoints: round trip and all-or-nothing failures."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from uq4r.backbones.pretrained import PRETRAINED
from uq4r.backbones.vggt import VGGT_CFGS, VGGTAggregator, vggt_tiny
from uq4r.heads.camera import CameraHead
from uq4r.io.state_dict import CheckpointError
from uq4r.io.weights import load_pretrained

SMALL = dict(VGGT_CFGS["vggt_tiny"], img_size=28, depth=2, out_layers=(0, 0, 1, 1))


def vggt_checkpoint(seed: int = 1) -> dict[str, torch.Tensor]:
    """A VGGT-layout state dict (aggregator.*, camera_head.*, plus a head we do not use)."""
    torch.manual_seed(seed)
    agg = VGGTAggregator(**SMALL)
    head = CameraHead(dim_in=64, trunk_depth=1, num_heads=2)
    sd = {f"aggregator.{k}": v.clone() + 0.1 for k, v in agg.state_dict().items()}
    sd.update({f"camera_head.{k}": v.clone() - 0.1 for k, v in head.state_dict().items()})
    sd["point_head.scratch.output_conv.weight"] = torch.zeros(3, 3)
    sd["track_head.feature_extractor.norm.weight"] = torch.zeros(4)
    return sd


def snapshot(m: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in m.state_dict().items()}


def assert_unchanged(m: torch.nn.Module, before: dict[str, torch.Tensor]) -> None:
    for k, v in m.state_dict().items():
        assert torch.equal(v, before[k]), f"{k} was modified by a failed load"


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_round_trip_aggregator_and_head(tmp_path, suffix):
    sd = vggt_checkpoint()
    path = tmp_path / f"vggt{suffix}"
    torch.save(sd, path) if suffix == ".pt" else save_file(sd, str(path))
    agg = vggt_tiny(pretrained=str(path), **{k: SMALL[k] for k in ("img_size", "depth", "out_layers")})
    head = load_pretrained(CameraHead(dim_in=64, trunk_depth=1, num_heads=2), path)
    for k, v in agg.state_dict().items():
        assert torch.equal(v, sd[f"aggregator.{k}"]), k
    for k, v in head.state_dict().items():
        assert torch.equal(v, sd[f"camera_head.{k}"]), k


@pytest.mark.parametrize(
    "corrupt, expected",
    [
        (
            lambda sd: sd.pop("aggregator.frame_blocks.1.attn.q_norm.weight"),
            r"missing keys.*frame_blocks\.1\.attn\.q_norm\.weight",
        ),
        (
            lambda sd: sd.__setitem__("aggregator.frame_blocks.0.attn.rope_cache", torch.zeros(2)),
            r"unexpected keys.*frame_blocks\.0\.attn\.rope_cache",
        ),
        (
            lambda sd: sd.__setitem__("aggregator.register_token", torch.zeros(1, 2, 3, 32)),
            r"wrong shapes.*register_token.*\(1, 2, 3, 32\)",
        ),
    ],
    ids=["missing", "extra", "wrong_shape"],
)
def test_mismatched_checkpoint_names_the_key_and_loads_nothing(tmp_path, corrupt, expected):
    sd = vggt_checkpoint()
    corrupt(sd)
    path = tmp_path / "bad.pt"
    torch.save(sd, path)
    agg = VGGTAggregator(**SMALL)
    before = snapshot(agg)
    with pytest.raises(CheckpointError, match=expected):
        load_pretrained(agg, path)
    assert_unchanged(agg, before)


def test_camera_head_wrong_shape_names_the_key(tmp_path):
    sd = vggt_checkpoint()
    sd["camera_head.pose_branch.fc2.bias"] = torch.zeros(7)
    head = CameraHead(dim_in=64, trunk_depth=1, num_heads=2)
    before = snapshot(head)
    with pytest.raises(CheckpointError, match=r"pose_branch\.fc2\.bias"):
        load_pretrained(head, sd)
    assert_unchanged(head, before)


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_truncated_file_names_the_file_and_loads_nothing(tmp_path, suffix):
    sd = vggt_checkpoint()
    full = tmp_path / f"full{suffix}"
    torch.save(sd, full) if suffix == ".pt" else save_file(sd, str(full))
    cut = tmp_path / f"truncated{suffix}"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size * 2 // 3])
    agg = VGGTAggregator(**SMALL)
    before = snapshot(agg)
    with pytest.raises(ValueError, match=f"truncated{suffix}.*truncated or corrupt"):
        load_pretrained(agg, cut)
    assert_unchanged(agg, before)
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        load_pretrained(agg, tmp_path / "nowhere.pt")


def test_pretrained_metadata_records_vggt_licence():
    for name in ("vggt_1b", "vggt_1b_commercial"):
        cfg = PRETRAINED[name]
        assert cfg.family == "vggt" and cfg.architecture == "vggt_1b"
        assert "VGGT License" in cfg.licence and cfg.source.startswith("https://")
    assert "commercial" in PRETRAINED["vggt_1b_commercial"].licence
