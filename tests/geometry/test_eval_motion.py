"""Derived products: motion-mask pair schedule and thresholding, frame-0 track queries, dynamic subset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uq4r.geometry.motion import (
    dynamic_track_mask,
    frame0_track_queries,
    motion_mask_pairs,
    motion_masks_from_flow,
    track_path_length,
    tracks_from_queries,
)


def test_motion_mask_pairs_follow_the_supplementary_recipe():
    s, t = motion_mask_pairs(5)
    assert s.tolist() == [0, 1, 2, 3, 4] and t.tolist() == [1, 2, 3, 4, 3]
    s, t = motion_mask_pairs(2)
    assert s.tolist() == [0, 1] and t.tolist() == [1, 0]
    with pytest.raises(ValueError, match="at least 2 frames"):
        motion_mask_pairs(1)


def test_motion_masks_threshold_after_metric_scale():
    flow = torch.zeros(3, 2, 2, 3, dtype=torch.float64)
    flow[0, 0, 0] = torch.tensor([0.015, 0.0, 0.0])  # 0.015 normalized units
    flow[1, 1, 1] = torch.tensor([0.0, 0.03, 0.0])
    flow[2, 0, 1] = torch.tensor([0.0, 0.0, 0.02])  # exactly at 0.02 m: not moving (strict)
    m = motion_masks_from_flow(flow)
    assert m.dtype == torch.bool and m.shape == (3, 2, 2)
    assert m.sum() == 1 and m[1, 1, 1]
    m2 = motion_masks_from_flow(flow.numpy(), scale=2.0)  # metric = 2 x normalized
    assert m2[0, 0, 0] and m2[1, 1, 1] and m2[2, 0, 1] and m2.sum() == 3
    per_frame = motion_masks_from_flow(flow, scale=torch.tensor([1.0, 0.5, 1.0]))
    assert per_frame.sum() == 0  # frame 1 now moves 0.015 m
    valid = torch.ones(3, 2, 2, dtype=torch.bool)
    valid[1, 1, 1] = False
    assert motion_masks_from_flow(flow, valid=valid).sum() == 0
    with pytest.raises(ValueError, match="finite and positive"):
        motion_masks_from_flow(flow, scale=0.0)
    with pytest.raises(ValueError, match="one value per frame"):
        motion_masks_from_flow(flow, scale=torch.ones(2))
    with pytest.raises(ValueError, match=r"\(N, \.\.\., 3\)"):
        motion_masks_from_flow(flow[..., :2])


def test_frame0_track_queries_round_trip():
    uv = torch.tensor([[[-0.5, 0.5], [0.1, 0.2], [0.9, -0.9]]])  # (B=1, Q=3, 2)
    q_uv, s, t = frame0_track_queries(uv, 4)
    assert q_uv.shape == (1, 12, 2) and s.shape == (1, 12) and t.shape == (1, 12)
    assert torch.all(s == 0) and t[0].tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert torch.equal(q_uv[0, 3:6], uv[0])
    # a fake model answer that encodes (target frame, query) must fold back to (T, Q)
    answer = torch.stack(
        [
            t.double(),
            torch.arange(12).remainder(3)[None].double().expand(1, 12),
            torch.zeros(1, 12, dtype=torch.float64),
        ],
        -1,
    )
    tracks = tracks_from_queries(answer, 4)
    assert tracks.shape == (1, 4, 3, 3)
    assert torch.equal(tracks[0, :, :, 0], torch.arange(4.0, dtype=torch.float64)[:, None].expand(4, 3))
    assert torch.equal(tracks[0, :, :, 1], torch.arange(3.0, dtype=torch.float64)[None].expand(4, 3))
    with pytest.raises(ValueError):
        tracks_from_queries(answer[:, :11], 4)
    with pytest.raises(ValueError, match="uv must be"):
        frame0_track_queries(torch.zeros(3), 4)


def test_dynamic_subset_by_path_length():
    tracks = np.zeros((4, 3, 3))
    tracks[:, 1, 0] = [0.0, 0.003, 0.006, 0.009]  # 0.009 m path: static
    tracks[:, 2, 1] = [0.0, 0.005, 0.0, 0.005]  # back and forth: 0.015 m path, net 0.005
    np.testing.assert_allclose(track_path_length(tracks).numpy(), [0.0, 0.009, 0.015], atol=1e-12)
    assert dynamic_track_mask(tracks).tolist() == [False, False, True]
    valid = np.ones((4, 3), bool)
    valid[3, 2] = False  # the last step of query 2 no longer counts
    assert dynamic_track_mask(tracks, valid=valid).tolist() == [False, False, False]
    tracks[3, 2] = np.nan  # invalid entries may hold anything
    assert dynamic_track_mask(tracks, valid=valid).tolist() == [False, False, False]
    with pytest.raises(ValueError, match="non-finite"):
        track_path_length(tracks)
    with pytest.raises(ValueError, match=r"\(T, Q, 3\)"):
        track_path_length(tracks[0])
