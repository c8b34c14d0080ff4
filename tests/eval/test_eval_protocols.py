"""Evaluation protocols and ``uq4r eval``: hand-computed WorldTrack cases, an oracle model, end-to-end runs, bad input."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from uq4r.data.sample import clip_scale
from uq4r.eval import protocols as P
from uq4r.eval.report import format_tables, write_report
from uq4r.geometry import extrinsics_intrinsics_to_encoding, invert_extrinsics, normalized_to_pixel
from uq4r.model import EncodedClip, QueryOutput

TRACK_KEYS = set(P.TRACK_KEYS)
CAMERA_KEYS = set(P.CAMERA_KEYS)
DEPTH_KEYS = set(P.DEPTH_KEYS)


def hand_clip(T: int = 3, step: float = 0.0625) -> dict:
    """3 frames, 2 tracks: one static at (0, 0, 2), one moving +step m in x per frame; orbit-free static camera."""
    traj = torch.zeros(T, 2, 3)
    traj[:, :, 2] = 2.0
    traj[:, 1, 0] = step * torch.arange(T, dtype=torch.float32)
    K = torch.tensor([[20.0, 0, 13.5], [0, 20.0, 13.5], [0, 0, 1]]).expand(T, 3, 3).clone()
    return {
        "images": torch.rand(T, 3, 28, 28),
        "extrinsics": torch.eye(4).expand(T, 4, 4).clone(),
        "intrinsics": K,
        "query_uv": torch.tensor([[0.0, 0.0], [0.5, 0.0]]),
        "trajectories": traj,
        "track_valid": torch.ones(T, 2, dtype=torch.bool),
        "track_visible": torch.ones(T, 2, dtype=torch.bool),
        "scale": torch.tensor(2.0),
        "dataset": "hand",
    }


# ----------------------------------------------------------------------------- clips
def test_synthetic_eval_clips_contract_and_held_out_seeds():
    clips = P.synthetic_eval_clips(num_clips=2, num_views=3, height=28, width=28, num_tracks=40)
    assert [c["seed"] for c in clips] == [P.EVAL_SEED, P.EVAL_SEED + 1]
    for i, c in enumerate(clips):
        P.validate_eval_clip(c, i)
        assert c["images"].shape == (3, 3, 28, 28) and c["trajectories"].shape == (3, 40, 3)
        assert c["track_valid"].all() and c["track_visible"][0].all()  # frame-0 queries
        assert c["dataset"] == "synthetic"
        assert torch.allclose(c["extrinsics"][0], torch.eye(4), atol=1e-5)
        assert float(c["scale"]) == pytest.approx(
            float(clip_scale(c["depth"], c["depth_valid"], c["intrinsics"], c["extrinsics"]))
        )
        # metric units: the frame-0 point lies on the GT depth ray of its (sub-pixel) query
        xy = normalized_to_pixel(c["query_uv"], 28, 28)
        X0 = c["trajectories"][0]
        K = c["intrinsics"][0]
        assert torch.allclose(X0[:, 0] / X0[:, 2] * K[0, 0] + K[0, 2], xy[:, 0], atol=1e-3)
        assert torch.allclose(X0[:, 1] / X0[:, 2] * K[1, 1] + K[1, 2], xy[:, 1], atol=1e-3)
    again = P.synthetic_eval_clips(num_clips=1, num_views=3, height=28, width=28, num_tracks=40)[0]
    assert torch.equal(again["trajectories"], clips[0]["trajectories"])  # deterministic


# ----------------------------------------------------------------------------- zero motion
def test_zero_motion_hand_computed():
    res = P.evaluate(None, [hand_clip()], "zero_motion")
    # errors = |flow| = 0 (static) and 0, 0.0625, 0.125 (moving) over 3 frames
    assert res["flow_epe"] == pytest.approx(0.1875 / 6)
    assert res["flow_tau"] == pytest.approx(500 / 6)  # 0.125 is not < 0.1
    assert res["flow_epe_t1"] == pytest.approx(0.1875 / 4)
    assert res["flow_tau_t1"] == pytest.approx(75.0)
    assert res["flow_epe_unaligned"] == pytest.approx(res["flow_epe"])
    assert res["point_epe"] == pytest.approx(0.1875 / 6)  # predicted point = frame-0 point
    assert res["point_apd"] == pytest.approx(100 * (5 / 6 + 3) / 4)
    assert res["dyn_point_epe"] == pytest.approx(0.1875 / 3)  # only the moving track is dynamic
    assert res["dyn_point_apd"] == pytest.approx(100 * (2 / 3 + 3) / 4)
    assert not (CAMERA_KEYS | DEPTH_KEYS) & set(res)  # model only
    assert res["hand/flow_epe"] == res["flow_epe"] and res["num_sequences"] == 1


def test_zero_motion_flow_epe_is_mean_gt_flow_magnitude():
    clips = P.synthetic_eval_clips(num_clips=3, num_views=4, height=28, width=28, num_tracks=64)
    seq: list = []
    res = P.evaluate(None, clips, "zero_motion", per_sequence=seq)
    mags = [(c["trajectories"] - c["trajectories"][:1]).norm(dim=-1).double() for c in clips]
    assert res["flow_epe"] == pytest.approx(float(np.mean([float(m.mean()) for m in mags])), rel=1e-6)
    assert res["flow_epe_t1"] == pytest.approx(float(np.mean([float(m[1:].mean()) for m in mags])), rel=1e-6)
    assert res["flow_tau"] == pytest.approx(
        float(np.mean([100 * float((m < 0.1).double().mean()) for m in mags])), rel=1e-6
    )
    for row, m in zip(seq, mags):
        assert row["point_epe"] == pytest.approx(float(m.mean()), rel=1e-6)
    assert res["flow_epe_unaligned"] == pytest.approx(res["flow_epe"])


def test_max_targets_keeps_first_frames():
    clip = hand_clip(T=5)
    short = {
        k: (v[:2] if isinstance(v, torch.Tensor) and v.ndim >= 2 and k != "query_uv" else v) for k, v in clip.items()
    }
    assert P.evaluate(None, [clip], "zero_motion", max_targets=2)["flow_epe"] == pytest.approx(
        P.evaluate(None, [short], "zero_motion")["flow_epe"]
    )


# ----------------------------------------------------------------------------- oracle model
class OracleModel(nn.Module):
    """Answers queries from a clip's ground truth at a wrong global scale: a perfect up-to-scale model."""

    def __init__(self, clip: dict, scale: float = 0.37) -> None:
        super().__init__()
        self.clip, self.s = clip, scale
        if "depth" not in clip:
            self.clip = {**clip, "depth": torch.ones(clip["images"].shape[0], *clip["images"].shape[-2:])}
        self.dummy = nn.Parameter(torch.zeros(1))

    def encode(self, images):
        T, H, W = images.shape[1], images.shape[-2], images.shape[-1]
        E = self.clip["extrinsics"][:T].clone()
        E[:, :3, 3] *= self.s
        cam = extrinsics_intrinsics_to_encoding(E, self.clip["intrinsics"][:T], H, W)[None]
        return EncodedClip(
            pyramid=[],
            targets=torch.zeros(1, T, 1, 1),
            cameras=[cam],
            camera_tokens=torch.zeros(1, T, 1),
            image_size=(H, W),
        )

    def query(self, enc, uv, s, t, chunk_size=None, heads=None):
        H, W = enc.image_size
        traj = self.clip["trajectories"]
        idx = torch.cdist(uv[0], self.clip["query_uv"][None].expand(1, -1, -1)[0]).argmin(-1)  # the matching track
        point = traj[t[0], idx] * self.s
        flow = (traj[t[0], idx] - traj[s[0], idx]) * self.s
        xy = normalized_to_pixel(uv[0], H, W).round().long()
        depth = self.clip["depth"][s[0], xy[:, 1].clamp(0, H - 1), xy[:, 0].clamp(0, W - 1)] * self.s
        return QueryOutput(point=point[None], flow=flow[None], depth=depth[None])


def test_oracle_model_scores_perfectly_after_alignment():
    clip = P.synthetic_eval_clips(num_clips=1, num_views=4, height=28, width=28, num_tracks=48, camera_motion="orbit")[
        0
    ]
    model = OracleModel(clip)
    res = P.evaluate(model, [clip])
    assert res["point_epe"] == pytest.approx(0.0, abs=1e-5) and res["point_apd"] == pytest.approx(100.0)
    assert res["dyn_point_epe"] == pytest.approx(0.0, abs=1e-5) and res["dyn_point_apd"] == pytest.approx(100.0)
    assert res["flow_epe"] == pytest.approx(0.0, abs=1e-5) and res["flow_tau"] == pytest.approx(100.0)
    assert res["flow_epe_t1"] == pytest.approx(0.0, abs=1e-5)
    assert res["auc@5"] == pytest.approx(1.0) and res["auc@30"] == pytest.approx(1.0)
    assert res["ate"] == pytest.approx(0.0, abs=1e-4) and res["rpe_rot"] == pytest.approx(0.0, abs=1e-2)
    assert res["depth_abs_rel"] == pytest.approx(0.0, abs=1e-6) and res["depth_delta1"] == pytest.approx(1.0)
    # unaligned = pred * recorded clip scale: off by exactly the oracle's wrong scale
    gt = clip["trajectories"].double()
    expect = float(((gt - gt[:1]) * (0.37 * float(clip["scale"]) - 1)).norm(dim=-1).mean())
    assert res["flow_epe_unaligned"] == pytest.approx(expect, rel=1e-4)


def test_static_and_two_view_cameras_are_nan_with_warning():
    clip = P.synthetic_eval_clips(num_clips=1, num_views=3, height=28, width=28, num_tracks=16, camera_motion="static")[
        0
    ]
    with pytest.warns(RuntimeWarning, match="does not move"):
        res = P.evaluate(OracleModel(clip), [clip])
    assert all(math.isnan(res[k]) for k in CAMERA_KEYS)
    assert math.isfinite(res["depth_abs_rel"]) and math.isfinite(res["point_epe"])
    two = P.synthetic_eval_clips(num_clips=1, num_views=2, height=28, width=28, num_tracks=16, camera_motion="orbit")[0]
    with pytest.warns(RuntimeWarning, match="collinear"):
        res = P.evaluate(OracleModel(two), [two])
    assert math.isnan(res["ate"]) and math.isnan(res["rpe_trans"]) and res["auc@30"] == pytest.approx(1.0)


def test_all_static_tracks_give_nan_dynamic_subset_with_warning():
    clip = hand_clip(step=0.0)
    with pytest.warns(RuntimeWarning, match="dynamic subset is empty"):
        res = P.evaluate(None, [clip], "zero_motion")
    assert math.isnan(res["dyn_point_apd"]) and math.isnan(res["dyn_point_epe"])
    assert res["point_epe"] == 0.0 and res["flow_epe"] == 0.0


class BiasedFlowOracle(OracleModel):
    """The oracle with 1 cm added to every flow component: never a zero predicted flow."""

    def query(self, enc, uv, s, t, chunk_size=None, heads=None):
        out = super().query(enc, uv, s, t, chunk_size)
        out.flow = out.flow + 0.01
        return out


def test_zero_median_flows_are_reported():
    clip = hand_clip()  # 4 of 6 pooled GT flows are zero
    with pytest.warns(RuntimeWarning, match="median GT flow magnitude is 0"):
        res = P.evaluate(BiasedFlowOracle(clip, 1.0), [clip])
    assert res["flow_epe"] == pytest.approx(0.1875 / 6)  # aligned flow collapsed to zero: the zero-motion error
    with pytest.warns(RuntimeWarning, match="median predicted norm is zero"):
        res = P.evaluate(OracleModel(clip, 1.0), [clip])  # predicted flows zero for 4 of 6 too
    assert math.isnan(res["flow_epe"]) and math.isfinite(res["flow_epe_t1"]) and res["point_epe"] == pytest.approx(0.0)


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "edit, err, match",
    [
        (lambda c: c.update(trajectories=c["trajectories"][:2]), ValueError, "trajectories must be"),
        (lambda c: c.update(query_uv=torch.zeros(3, 2)), ValueError, "trajectories must be"),
        (lambda c: c.update(track_valid=c["track_valid"][:, :1]), ValueError, "track_valid must be"),
        (
            lambda c: c["extrinsics"].__setitem__((1, 0, 3), float("nan")),
            ValueError,
            r"non-finite values in view\(s\) \[1\]",
        ),
        (lambda c: c.update(extrinsics=c["extrinsics"][:2]), ValueError, "extrinsics must be"),
        (lambda c: c["track_valid"].__setitem__((0, 1), False), ValueError, "not valid at frame 0"),
        (lambda c: c["trajectories"].__setitem__((2, 1, 0), float("inf")), ValueError, "non-finite values at valid"),
        (lambda c: c.pop("intrinsics"), KeyError, "lacks required keys"),
        (lambda c: c.pop("track_valid"), KeyError, "track fields come together"),
        (lambda c: c.update(scale=torch.tensor(0.0)), ValueError, "scale must be finite and positive"),
    ],
)
def test_bad_input_raises_naming_the_problem(edit, err, match):
    clip = hand_clip()
    edit(clip)
    with pytest.raises(err, match=match):
        P.evaluate(None, [clip], "zero_motion")


def test_bad_arguments():
    with pytest.raises(ValueError, match="predictor"):
        P.evaluate(None, [hand_clip()], "oracle")
    with pytest.raises(ValueError, match="no clips"):
        P.evaluate(None, [], "zero_motion")
    with pytest.raises(ValueError, match="needs a model"):
        P.evaluate(None, [hand_clip()], "model")
    with pytest.raises(ValueError, match="max_targets"):
        P.evaluate(None, [hand_clip()], "zero_motion", max_targets=0)


# ----------------------------------------------------------------------------- aggregation / report
def test_macro_average_is_unweighted_over_datasets_and_skips_nan():
    rows = [("a", {"x": 1.0, "y": 2.0}), ("a", {"x": 3.0, "y": math.nan}), ("b", {"x": 10.0})]
    out = P.aggregate(rows)
    assert out["a/x"] == 2.0 and out["a/y"] == 2.0 and out["b/x"] == 10.0
    assert out["x"] == 6.0  # (2 + 10) / 2, not (1 + 3 + 10) / 3
    assert out["y"] == 2.0 and out["a/num_sequences"] == 2 and out["num_datasets"] == 2


def test_report_layout_and_files(tmp_path):
    r = {
        "trained": {
            "a/flow_tau": 50.0,
            "a/flow_epe": 0.1,
            "b/flow_tau": 70.0,
            "b/flow_epe": math.nan,
            "flow_tau": 60.0,
            "flow_epe": 0.1,
            "a/num_sequences": 2.0,
            "b/num_sequences": 1.0,
        },
        "zero_motion": {"a/flow_tau": 10.0, "flow_tau": 10.0},
    }
    md = write_report(r, tmp_path)
    lines = md.splitlines()
    head = next(line for line in lines if line.startswith("| Method"))
    assert head.split("|")[2].strip() == "a" and head.split("|")[4].strip() == "b" and "Macro Avg." in head
    assert "| trained | 50.00 | 0.1000 | 70.00 | - | 60.00 | 0.1000 |" in md
    assert "Camera pose" not in md  # no method reports it
    assert (tmp_path / "eval.md").read_text() == md
    data = json.loads((tmp_path / "eval.json").read_text())
    assert data["trained"]["b/flow_epe"] is None and data["trained"]["flow_tau"] == 60.0
    csv_lines = (tmp_path / "eval.csv").read_text().splitlines()
    assert csv_lines[0] == "method,dataset,metric,value" and "trained,macro,flow_tau,60.0" in csv_lines
    with pytest.raises(ValueError):
        format_tables({})


# ----------------------------------------------------------------------------- end to end
def test_uq4r_eval_cli_synthetic_with_checkpoint(tmp_path):
    import uq4r
    from uq4r.cli import main as cli
    from uq4r.io.checkpoint import save_model_checkpoint

    model = uq4r.create_model("uq4r_tiny")
    ckpt = save_model_checkpoint(model, tmp_path / "tiny.ckpt")
    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # degenerate synthetic camera paths are reported as NaN
        rc = cli(
            [
                "eval",
                "--checkpoint",
                str(ckpt),
                "--data",
                "synthetic",
                "--num-clips",
                "2",
                "--views",
                "3",
                "--size",
                "28",
                "28",
                "--num-tracks",
                "32",
                "--out",
                str(out),
            ]
        )
    assert rc == 0
    data = json.loads((out / "eval.json").read_text())
    assert set(data) == {"trained", "zero_motion", "static_camera", "constant_velocity", "pose_from_gt"}
    assert TRACK_KEYS | CAMERA_KEYS | DEPTH_KEYS <= set(data["trained"])
    assert all(data["trained"][k] is not None for k in TRACK_KEYS | DEPTH_KEYS | {"auc@5", "auc@30"})
    assert data["trained"]["num_sequences"] == 2 and data["trained"]["synthetic/num_sequences"] == 2
    assert TRACK_KEYS <= set(data["zero_motion"]) and not CAMERA_KEYS & set(data["zero_motion"])
    md = (out / "eval.md").read_text()
    assert "| trained |" in md and "| zero_motion |" in md and "Macro Avg." in md
    assert len(json.loads((out / "per_sequence.json").read_text())) == 2


def test_uq4r_eval_cli_room_folder_camera_and_depth_only(tmp_path, shared_dir, capsys):
    room = shared_dir / "data" / "room"
    out = tmp_path / "room"
    rc = P.main(
        [
            "uq4r_tiny",
            "--data",
            str(room),
            "--views",
            "4",
            "--size",
            "56",
            "70",
            "--depth-stride",
            "2",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    data = json.loads((out / "eval.json").read_text())
    # no tracks: no zero-motion row, nor the solver on ground-truth correspondences; one clip: no
    # other clips to take a constant-velocity step from
    assert set(data) == {"untrained", "static_camera"}
    res = data["untrained"]
    assert not TRACK_KEYS & set(res)
    assert all(res[k] is not None for k in CAMERA_KEYS | DEPTH_KEYS)
    assert 0.0 <= res["auc@30"] <= 1.0 and res["depth_abs_rel"] >= 0 and res["room/num_sequences"] == 1
    assert "Video depth" in capsys.readouterr().out


def test_folder_clip_geometry_matches_condition(shared_dir):
    room = shared_dir / "data" / "room"
    clip = P.load_folder_clips(room, num_views=3, size=(56, 70))[0]
    cond = np.load(room / "condition.npz")
    c2w = torch.as_tensor(cond["poses"][:3], dtype=torch.float64)
    expect = invert_extrinsics(c2w) @ c2w[:1]  # poses are camera-to-world; world becomes view 0
    assert torch.allclose(clip["extrinsics"].double(), expect, atol=1e-5)
    assert clip["images"].shape == (3, 3, 56, 70) and clip["depth"].shape == (3, 56, 70)
    K = torch.as_tensor(cond["intrinsics"][0], dtype=torch.float64)
    assert float(clip["intrinsics"][0, 0, 0]) == pytest.approx(float(K[0, 0]) * 70 / 434, rel=1e-5)
    assert float(clip["intrinsics"][0, 0, 2]) == pytest.approx((float(K[0, 2]) + 0.5) * 70 / 434 - 0.5, rel=1e-5)


def test_zero_motion_correspondence_is_the_source_pixel() -> None:
    """The zero_motion row scores 'no 2D motion': the median pixel distance of each visible track from its frame-0 pixel."""
    from uq4r.eval.diagnostics import gt_track_uv
    from uq4r.geometry import normalized_to_pixel

    clips = P.synthetic_eval_clips(num_clips=2, num_views=3, height=56, width=56, num_tracks=64)
    got = P.evaluate(None, clips, predictor="zero_motion")["corr_px_median"]
    per_clip = []
    for c in clips:
        uv = normalized_to_pixel(gt_track_uv(c["trajectories"], c["extrinsics"], c["intrinsics"], 56, 56), 56, 56)
        vis = c["track_visible"].bool() & c["track_valid"].bool() & (torch.arange(3)[:, None] >= 1)
        per_clip.append(float((uv - uv[:1]).norm(dim=-1)[vis].median()))
    assert got == pytest.approx(sum(per_clip) / len(per_clip), rel=1e-6)
    assert got > 0.5  # the clips move: a trained corr head has this to beat
