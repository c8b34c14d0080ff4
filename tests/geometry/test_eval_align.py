"""Umeyama / median-scale alignment: exact recovery, evo parity, degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from uq4r.geometry.align import align_trajectory, check_poses, median, median_scale, umeyama


def _random_rotation(g: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    return q * torch.sign(torch.linalg.det(q))


def _random_c2w(n: int, g: torch.Generator) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    for k in range(n):
        T[k, :3, :3] = _random_rotation(g)
    T[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return T


def test_umeyama_recovers_known_similarity():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(50, 3, generator=g, dtype=torch.float64)
    R, t, s = _random_rotation(g), torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64), 2.5
    y = s * x @ R.T + t
    R2, t2, s2 = umeyama(x, y, with_scale=True)
    assert torch.allclose(R2, R, atol=1e-10) and torch.allclose(t2, t, atol=1e-10)
    assert s2 == pytest.approx(s, rel=1e-12)
    _, _, s3 = umeyama(x, y, with_scale=False)
    assert s3 == 1.0


def test_umeyama_matches_evo():
    geometry = pytest.importorskip("evo.core.geometry")
    g = torch.Generator().manual_seed(2)
    x = torch.randn(40, 3, generator=g, dtype=torch.float64)
    y = 0.7 * x @ _random_rotation(g).T + 0.05 * torch.randn(40, 3, generator=g, dtype=torch.float64)
    for with_scale in (True, False):
        r_e, t_e, s_e = geometry.umeyama_alignment(x.numpy().T.copy(), y.numpy().T.copy(), with_scale)
        R, t, s = umeyama(x, y, with_scale)
        np.testing.assert_allclose(R.numpy(), r_e, atol=1e-12)
        np.testing.assert_allclose(t.numpy(), t_e, atol=1e-12)
        assert s == pytest.approx(s_e, rel=1e-12)


def test_align_trajectory_undoes_similarity_and_accepts_numpy_3x4():
    g = torch.Generator().manual_seed(3)
    gt = _random_c2w(10, g)
    S = torch.eye(4, dtype=torch.float64)
    S[:3, :3], S[:3, 3] = _random_rotation(g), torch.tensor([3.0, 0.0, -1.0], dtype=torch.float64)
    pred = torch.linalg.inv(S) @ gt  # rigid change of world frame
    pred[:, :3, 3] *= 0.25  # and of scale
    aligned, params = align_trajectory(pred[:, :3, :].numpy(), gt, "sim3")
    assert torch.allclose(aligned, gt, atol=1e-9)
    assert params["s"] == pytest.approx(4.0, rel=1e-10)
    aligned_se3, p3 = align_trajectory(pred, gt, "se3")
    assert p3["s"] == 1.0 and not torch.allclose(aligned_se3, gt, atol=1e-3)
    same, _ = align_trajectory(pred, gt, "none")
    assert torch.equal(same, pred)


def test_degenerate_and_bad_poses_raise():
    g = torch.Generator().manual_seed(4)
    gt = _random_c2w(5, g)
    with pytest.raises(ValueError, match="at least 3"):
        align_trajectory(gt[:2], gt[:2], "sim3")
    line = gt.clone()
    line[:, :3, 3] = torch.linspace(0, 1, 5, dtype=torch.float64)[:, None] * torch.tensor(
        [1.0, 2.0, 3.0], dtype=torch.float64
    )
    with pytest.raises(ValueError, match="degenerate"):
        align_trajectory(line, line, "sim3")
    with pytest.raises(ValueError, match="same number"):
        align_trajectory(gt, gt[:4], "sim3")
    bad = gt.clone()
    bad[2, 0, 3] = math.nan
    with pytest.raises(ValueError, match=r"non-finite values in pose\(s\) \[2\]"):
        check_poses(bad, "pred")
    with pytest.raises(ValueError, match="transposed"):
        check_poses(gt.transpose(-1, -2), "pred")
    scaled = gt.clone()
    scaled[1, :3, :3] *= 2
    with pytest.raises(ValueError, match="SO\\(3\\)"):
        check_poses(scaled, "pred")
    with pytest.raises(ValueError, match="align must be"):
        align_trajectory(gt, gt, "sim2")
    with pytest.raises(TypeError):
        check_poses("poses", "pred")


def test_median_scale_hand_computed():
    assert float(median(torch.tensor([3.0, 1.0, 2.0, 10.0], dtype=torch.float64))) == 2.5
    assert float(median(torch.tensor([3.0, 1.0, 2.0], dtype=torch.float64))) == 2.0
    # gt norms 1, 2, 3 (median 2); pred norms 2, 4, 100 (median 4) -> s = 0.5
    gt = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]])
    pred = np.array([[2.0, 0, 0], [0, 0, -4.0], [100.0, 0, 0]])
    assert median_scale(pred, gt) == pytest.approx(0.5)
    # the mask drops the last point: medians 1.5 / 3
    assert median_scale(pred, gt, mask=np.array([1, 1, 0])) == pytest.approx(0.5)
    assert median_scale(pred, gt, mask=np.array([1, 0, 1])) == pytest.approx(2.0 / 51.0)
    with pytest.raises(ValueError, match="no points"):
        median_scale(pred, gt, mask=np.zeros(3))
    with pytest.raises(ValueError, match="zero"):
        median_scale(np.zeros((3, 3)), gt)
    with pytest.raises(ValueError, match="equal shapes"):
        median_scale(pred[:2], gt)
