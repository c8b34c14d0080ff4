"""Camera rows a head must beat (static, constant velocity), the pose solver, and per-motion camera means."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from uq4r.eval import camera_baselines as cb
from uq4r.eval.clips import synthetic_eval_clips
from uq4r.eval.evaluation import evaluate
from uq4r.eval.scoring import evaluate_clip
from uq4r.factory import create_model


def _rot_z(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _rigid(R: torch.Tensor, t: list[float]) -> torch.Tensor:
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3] = R
    E[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return E


def test_weighted_procrustes_recovers_a_known_rigid_motion():
    g = torch.Generator().manual_seed(0)
    src = torch.randn(50, 3, generator=g, dtype=torch.float64)
    E = _rigid(_rot_z(0.7) @ torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64), [0.3, -1, 2])
    dst = src @ E[:3, :3].T + E[:3, 3]
    est = cb.weighted_procrustes(src[None], dst[None], torch.ones(1, 50, dtype=torch.float64))[0]
    assert torch.allclose(est, E, atol=1e-9)


def test_ransac_procrustes_ignores_outliers_and_zero_weights():
    g = torch.Generator().manual_seed(1)
    src = torch.randn(2, 80, 3, generator=g, dtype=torch.float64)
    E = _rigid(_rot_z(-0.4), [1.0, 0.5, -0.2])
    dst = src @ E[:3, :3].T + E[:3, 3]
    dst[:, :24] += 5.0 * torch.randn(2, 24, 3, generator=g, dtype=torch.float64)  # 30 % gross outliers
    w = torch.ones(2, 80, dtype=torch.float64)
    w[1, 70:] = 0.0
    src[1, 70:] = float("nan")  # invalid points carry zero weight and NaN values
    est = cb.ransac_procrustes(src, dst, w, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(est, E.expand(2, 4, 4), atol=1e-8)
    plain = cb.weighted_procrustes(torch.nan_to_num(src[:1]), dst[:1], w[:1])[0]
    assert not torch.allclose(plain, E, atol=1e-2)  # the outliers do pull a plain fit away


def test_static_and_constant_velocity_poses():
    assert torch.equal(cb.static_camera(3), torch.eye(4, dtype=torch.float64).repeat(3, 1, 1))
    step = _rigid(_rot_z(0.1), [0.0, 0.0, 0.5])
    P = cb.constant_velocity(4, step)
    for k in range(4):  # closed form of step^k: a rotation by k * 0.1 and k * 0.5 along z
        assert torch.allclose(P[k], _rigid(_rot_z(0.1 * k), [0.0, 0.0, 0.5 * k]), atol=1e-12)
    mean = cb.mean_step(torch.stack([_rigid(_rot_z(0.2), [1.0, 0, 0]), _rigid(_rot_z(0.4), [3.0, 0, 0])]))
    assert torch.allclose(mean, _rigid(_rot_z(0.3), [2.0, 0, 0]), atol=1e-9)


def test_pose_from_gt_is_the_solver_upper_reference():
    clip = synthetic_eval_clips(1, 5, 56, 56, 256, camera_motion="orbit")[0]
    G = clip["extrinsics"].double()
    G = G @ torch.linalg.inv(G[:1])
    E = cb.pose_from_gt(clip)
    assert torch.allclose(E[0], torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert (E - G).abs().max() < 5e-3


def test_pose_from_queries_gives_finite_poses_with_view0_identity():
    torch.manual_seed(0)
    model = create_model("uq4r_tiny").eval()
    images = torch.rand(1, 3, 3, 42, 42)
    with torch.no_grad():
        enc = model.encode(images)
        E = cb.pose_from_queries(model, enc, stride=6)
    assert E.shape == (3, 4, 4) and torch.isfinite(E).all()
    assert torch.allclose(E[0], torch.eye(4, dtype=torch.float64), atol=1e-9)
    R = E[:, :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-9)


def test_static_camera_ate_is_the_spread_of_the_true_centres():
    clip = synthetic_eval_clips(1, 5, 42, 42, 64, camera_motion="orbit")[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = evaluate_clip(None, clip, "static_camera")
    c = torch.linalg.inv(clip["extrinsics"].double())[:, :3, 3]
    rms = float(((c - c.mean(0)) ** 2).sum(-1).mean().sqrt())  # all cameras at the centroid: Sim(3)'s limit
    assert math.isclose(m["ate"], rms, rel_tol=1e-6)
    assert m["auc@30"] == 0.0  # every translation direction is undefined -> 90 degrees


def test_evaluate_reports_camera_keys_per_motion_kind():
    clips = synthetic_eval_clips(3, 4, 42, 42, 64)
    clips[0]["camera_motion"], clips[1]["camera_motion"], clips[2]["camera_motion"] = "orbit", "orbit", "dolly"
    per_seq: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = evaluate(None, clips, "pose_from_gt", per_sequence=per_seq)
        cv = evaluate(None, clips, "constant_velocity")
    assert out["num_sequences|orbit"] == 2.0 and out["num_sequences|dolly"] == 1.0
    assert math.isclose(out["auc@30|orbit"], (per_seq[0]["auc@30"] + per_seq[1]["auc@30"]) / 2)
    assert math.isclose(out["auc@30|dolly"], per_seq[2]["auc@30"])
    assert "auc@30" in cv and "auc@30|orbit" in cv


class _OracleModel:
    """A model whose queries are the generator's exact ground truth: depth of view s, correspondence in view t."""

    def __init__(self, scene) -> None:
        self.scene = scene

    def query(self, enc, uv, s, t, chunk_size=None, heads=None):
        from uq4r.model import QueryOutput

        uv = uv[0]
        t = torch.as_tensor(t).reshape(-1).expand(uv.shape[0])  # an int t means every query
        zero = torch.zeros_like(t)
        corr = self.scene.query(uv, zero, t)["target_uv"]
        depth = self.scene.query(uv, zero, zero)["target_point"][:, 2]  # world = view 0's camera
        return QueryOutput(corr=corr[None], depth=depth[None])


def test_pose_from_correspondence_recovers_the_true_poses_from_exact_queries():
    from types import SimpleNamespace

    from uq4r.data.synthetic import SyntheticScene
    from uq4r.geometry import invert_extrinsics

    scene = SyntheticScene(seed=7, num_views=4, height=56, width=56, camera_motion="orbit", object_speed=(0.15, 0.4))
    K = scene.K.double()
    enc = SimpleNamespace(
        image_size=(56, 56),
        num_views=4,
        targets=torch.zeros(1),
        cameras=[None],
        camera_matrices=lambda: (None, K[None]),
    )
    E = cb.pose_from_correspondence(_OracleModel(scene), enc, stride=4)
    G = invert_extrinsics(scene.cam_c2w.double())
    G = G @ torch.linalg.inv(G[:1])
    assert torch.allclose(E[0], torch.eye(4, dtype=torch.float64))
    # moving objects' pixels are RANSAC's outliers; the camera comes out of the static room
    d = E[1:] @ torch.linalg.inv(G[1:])
    rot = torch.rad2deg(torch.acos(((d[:, :3, :3].diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert rot.max() < 0.05 and (E[1:, :3, 3] - G[1:, :3, 3]).norm(dim=-1).max() < 2e-3
    with pytest.raises(ValueError, match="camera head"):
        cb.pose_from_correspondence(_OracleModel(scene), SimpleNamespace(cameras=[], image_size=(56, 56)))
