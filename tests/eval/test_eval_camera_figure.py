"""cameras.png: estimated vs true camera trajectories with the baseline rows."""

from __future__ import annotations

import warnings

import numpy as np
import torch

from uq4r.eval.camera_figure import camera_trajectories, camera_trajectories_figure
from uq4r.eval.clips import synthetic_eval_clips
from uq4r.factory import create_model


def test_trajectories_hold_every_row_and_the_truth(tmp_path):
    torch.manual_seed(0)
    model = create_model("uq4r_tiny").eval()
    clips = synthetic_eval_clips(2, 3, 42, 42, 32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = camera_trajectories(model, clips)
        camera_trajectories_figure(model, clips, tmp_path / "cameras.png")
    assert set(rows[0]) == {"truth", "camera head", "pose from queries", "static camera", "constant velocity"}
    truth = torch.linalg.inv(clips[0]["extrinsics"].double())[:, :3, 3].numpy()
    np.testing.assert_allclose(rows[0]["truth"], truth, atol=1e-6)
    for xyz in rows[1].values():
        assert xyz.shape == (3, 3) and np.isfinite(xyz).all()
    png = (tmp_path / "cameras.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
