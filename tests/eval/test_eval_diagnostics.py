"""Learning diagnostics: hand cases for each number and the baseline rows that use them."""

from __future__ import annotations

import math

import pytest
import torch

from uq4r.eval.diagnostics import corr_px_errors, depth_pearson, flow_cos, flow_in_views, gt_track_uv, pearson
from uq4r.eval.protocols import evaluate, synthetic_eval_clips
from uq4r.geometry import pixel_to_normalized


def test_pearson_hand_cases():
    x = torch.arange(10.0)
    assert pearson(x, 2 * x + 3) == pytest.approx(1.0)
    assert pearson(x, -x) == pytest.approx(-1.0)
    assert pearson(x, torch.ones(10)) == 0.0  # a constant prediction has no ordering
    with pytest.raises(ValueError, match="shapes differ"):
        pearson(x, x[:5])


def test_depth_pearson_ignores_invalid_pixels():
    gt = torch.rand(2, 4, 4) + 1
    valid = torch.ones(2, 4, 4, dtype=torch.bool)
    pred = gt.clone()
    pred[0, 0, 0] = 100.0
    valid[0, 0, 0] = False  # the outlier sits on an invalid pixel
    assert depth_pearson(pred, gt, valid) == pytest.approx(1.0)
    assert depth_pearson(-pred, gt, valid) == pytest.approx(-1.0)


def test_corr_px_errors_in_pixels():
    H, W = 10, 20
    gt = pixel_to_normalized(torch.tensor([[3.0, 4.0], [10.0, 5.0]]), H, W)
    pred = pixel_to_normalized(torch.tensor([[6.0, 8.0], [10.0, 5.0]]), H, W)
    err = corr_px_errors(pred, gt, torch.tensor([True, True]), H, W)
    assert err.tolist() == pytest.approx([5.0, 0.0])


def test_flow_cos_zero_prediction_and_opposite():
    gt = torch.tensor([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 0]])
    m = torch.ones(3, dtype=torch.bool)
    assert flow_cos(gt * 3, gt, m) == pytest.approx(1.0)  # the static row is left out
    assert flow_cos(-gt, gt, m) == pytest.approx(-1.0)
    assert flow_cos(torch.zeros(3, 3), gt, m) == 0.0
    with pytest.raises(ValueError, match="no moving"):
        flow_cos(gt, torch.zeros(3, 3), m)


def test_flow_in_views_rotates_into_each_view_and_checks_shapes():
    # view 0 looks along world z; view 1 is turned 90 degrees about y (world x is its optical axis)
    e = torch.eye(4).repeat(2, 1, 1)
    e[1, :3, :3] = torch.tensor([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])
    e[1, :3, 3] = torch.tensor([5.0, 0, 0])  # translation does not act on a displacement
    flow = torch.tensor([[[1.0, 0, 0]], [[1.0, 0, 0]]])
    cam = flow_in_views(flow, e)
    assert torch.allclose(cam[0, 0], torch.tensor([1.0, 0, 0]))  # across view 0's axis
    assert torch.allclose(cam[1, 0], torch.tensor([0.0, 0, 1]))  # along view 1's axis
    with pytest.raises(ValueError, match=r"flow must be \(T, N, 3\)"):
        flow_in_views(flow[0], e)
    with pytest.raises(ValueError, match=r"extrinsics must be \(2, 4, 4\)"):
        flow_in_views(flow, e[:1])


def test_gt_track_uv_matches_generator_projection():
    from uq4r.data.synthetic import SyntheticScene

    scene = SyntheticScene(3, 3, 28, 28)
    c = scene.render()
    uv = torch.rand(16, 2) * 1.6 - 0.8
    gt = scene.query(uv.repeat(3, 1), torch.zeros(48, dtype=torch.long), torch.arange(3).repeat_interleave(16))
    proj = gt_track_uv(gt["target_point"].reshape(3, 16, 3), c.extrinsics, c.intrinsics, 28, 28)
    assert torch.allclose(proj.float(), gt["target_uv"].reshape(3, 16, 2), atol=1e-4)


def test_baseline_rows_report_the_diagnostics():
    clips = synthetic_eval_clips(num_clips=2, num_views=3, height=28, width=28, num_tracks=32)
    zero = evaluate(None, clips, "zero_motion")
    assert zero["flow_cos_t1"] == 0.0 and zero["flow_epe_t1_unaligned"] > 0
    const = evaluate(None, clips, "constant_depth")
    assert const["depth_pearson"] == 0.0 and 0 < const["depth_abs_rel"] < 1
    import uq4r

    model = uq4r.create_model("uq4r_tiny", **{"backbone.depth": 4, "backbone.out_layers": [0, 1, 2, 3]}).eval()
    r = evaluate(model, clips)
    for key in ("depth_pearson", "corr_px_median", "flow_cos_t1", "flow_epe_t1_unaligned", "flow_cos_t1_lateral"):
        assert math.isfinite(r[key]), key
    assert -1 <= r["depth_pearson"] <= 1 and -1 <= r["flow_cos_t1"] <= 1
    assert -1 <= r["flow_cos_t1_lateral"] <= 1 and -1 <= r["flow_axial_r_t1"] <= 1
    assert zero["flow_cos_t1_lateral"] == 0.0 and zero["flow_axial_r_t1"] == 0.0  # no motion, no direction


def test_flow_split_of_a_prediction_with_the_optical_axis_part_reversed():
    """The true flow with its optical-axis part negated: lateral cosine 1, axial r -1, overall cosine below 1."""
    from uq4r.eval.scoring import _diagnostics

    clip = synthetic_eval_clips(num_clips=1, num_views=3, height=28, width=28, num_tracks=64, object_speed=(0.3, 0.5))[
        0
    ]
    gt = clip["trajectories"].double()
    cam = flow_in_views(gt - gt[:1], clip["extrinsics"].double())
    cam[..., 2] = -cam[..., 2]
    pred = torch.einsum("tji,tnj->tni", clip["extrinsics"].double()[:, :3, :3], cam)  # back to the world frame
    d = _diagnostics(pred, None, clip, 1.0, "clip")
    assert d["flow_cos_t1_lateral"] == pytest.approx(1.0)
    assert d["flow_axial_r_t1"] == pytest.approx(-1.0)
    assert d["flow_cos_t1"] < 0.99
