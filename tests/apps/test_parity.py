"""check-parity: shipped reference fixtures, other sizes / batches / shapes, failure reporting."""

from __future__ import annotations

import pytest
import torch

from uq4r.apps import parity
from uq4r.apps.parity import make_vggt_fixture as make_fixture
from uq4r.apps.parity import run_vggt_fixture as run_fixture


@pytest.fixture(scope="module")
def vggt_fixture(shared_dir):
    return parity.load_fixture(shared_dir / "fixtures" / "vggt" / "vggt_tiny_parity.pt")


def test_shipped_vggt_fixture_matches_reference(vggt_fixture):
    diffs = parity.check_parity(vggt_fixture)
    assert set(diffs) == (
        {f"aggregated_tokens.{i}" for i in range(4)}
        | {f"pose_enc_list.{i}" for i in range(4)}
        | {"patch_start_idx", "extrinsic_last"}
    )
    assert max(diffs.values()) <= 1e-4, diffs


def test_cli_on_shipped_fixtures(shared_dir, capsys):
    vggt_path = shared_dir / "fixtures" / "vggt" / "vggt_tiny_parity.pt"
    assert parity.main([str(vggt_path)]) == 0
    out = capsys.readouterr().out
    assert "vggt format" in out and "pose_enc_list.3" in out and "PASS" in out


def test_cli_on_shipped_da3_fixture(shared_dir, capsys):
    path = shared_dir / "fixtures" / "da3" / "da3_tiny_parity.pt"
    diffs = parity.check_parity(path)
    assert any(k.startswith("outputs/feats.") for k in diffs)
    assert any(k.startswith("outputs_saddle_balanced/camera_tokens.") for k in diffs)
    assert max(diffs.values()) <= 1e-4, diffs
    assert parity.main([str(path)]) == 0


def test_batch_of_two_reproduces_reference_for_each_clip(vggt_fixture):
    """B=2 with the reference clip first: clip 0's outputs still equal the reference outputs."""
    fx = dict(vggt_fixture)
    fx["images"] = torch.cat([fx["images"], torch.rand_like(fx["images"])], dim=0)
    ours = run_fixture(fx)
    ref = parity.flatten_outputs({k: vggt_fixture[k] for k in ("aggregated_tokens", "pose_enc_list", "extrinsic_last")})
    for name, r in ref.items():
        assert ours[name].shape[0] == 2
        torch.testing.assert_close(ours[name][:1], r, atol=1e-5, rtol=1e-5, msg=name)


def _other_config():
    return {
        "aggregator": dict(
            img_size=28,
            patch_size=14,
            embed_dim=48,
            depth=2,
            num_heads=3,
            num_register_tokens=2,
            patch_embed="conv",
            aa_order=["global", "frame"],
            aa_block_size=2,
            qk_norm=True,
            rope_freq=100,
            init_values=0.05,
        ),
        "camera_head": dict(
            dim_in=96,
            trunk_depth=2,
            num_heads=3,
            mlp_ratio=2,
            init_values=0.01,
            trans_act="linear",
            quat_act="linear",
            fl_act="relu",
        ),
        "camera_head_num_iterations": 3,
    }


def test_generated_fixture_other_size_batch_and_shape(tmp_path, capsys):
    fx = make_fixture(_other_config(), torch.rand(2, 4, 3, 42, 28))
    assert fx["aggregated_tokens"][0].shape == (2, 4, 3 + 6, 96)
    assert fx["patch_start_idx"] == 3 and len(fx["pose_enc_list"]) == 3
    path = tmp_path / "other.pt"
    torch.save(fx, path)
    diffs = parity.check_parity(path)
    assert len(diffs) == 2 + 1 + 3 + 1 and max(diffs.values()) == 0.0
    assert parity.main([str(path)]) == 0

    # A stored output that disagrees is reported by name and fails the run.
    fx["pose_enc_list"][1] = fx["pose_enc_list"][1] + 1e-3
    torch.save(fx, path)
    assert parity.main([str(path)]) == 1
    line = [ln for ln in capsys.readouterr().out.splitlines() if "pose_enc_list.1" in ln][-1]
    assert "FAIL" in line and "1.000e-03" in line


def test_missing_or_misshaped_outputs_fail():
    fx = make_fixture(_other_config(), torch.rand(1, 2, 3, 28, 28))
    fx["extrinsic_last"] = fx["extrinsic_last"][..., :3]
    fx["pose_enc_list"].append(fx["pose_enc_list"][-1])  # a 4th step we do not produce
    diffs, notes = parity._run(fx)
    assert diffs["extrinsic_last"] == float("inf") and "shape" in notes["extrinsic_last"]
    assert diffs["pose_enc_list.3"] == float("inf") and "not produced" in notes["pose_enc_list.3"]


def test_bad_files_and_weights_give_clear_errors(tmp_path, vggt_fixture, capsys):
    good = tmp_path / "good.pt"
    torch.save(vggt_fixture, good)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.pt"):
        parity.load_fixture(cut)
    assert parity.main([str(cut)]) == 1
    assert "cut.pt" in capsys.readouterr().err

    fx = dict(vggt_fixture)
    fx["state_dict"] = {k: v for k, v in fx["state_dict"].items() if k != "aggregator.global_blocks.1.ls2.gamma"}
    with pytest.raises(KeyError, match="global_blocks.1.ls2.gamma"):
        parity.check_parity(fx)
    with pytest.raises(ValueError, match="unknown parity fixture format"):
        parity.detect_format({"config": {}, "state_dict": {}, "images": torch.zeros(1)})
