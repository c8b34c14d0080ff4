"""Metrics proven against the references: evo (ATE/RPE), VGGT's AUC fixture, hand-computed WorldTrack cases."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from uq4r.eval import metrics as M
from uq4r.geometry.motion import dynamic_track_mask

TRAJ = "data/trajectories"


# ----------------------------------------------------------------------------- evo oracle
@pytest.fixture(scope="module")
def evo():
    pytest.importorskip("evo")
    from evo.core import metrics as em
    from evo.core import sync
    from evo.tools import file_interface

    return em, sync, file_interface


@pytest.fixture(scope="module")
def kitti(shared_dir, evo):
    _, _, fi = evo
    d = shared_dir / TRAJ
    return fi.read_kitti_poses_file(str(d / "KITTI_00_gt.txt")), fi.read_kitti_poses_file(str(d / "KITTI_00_ORB.txt"))


@pytest.fixture(scope="module")
def tum(shared_dir, evo):
    _, sync, fi = evo
    d = shared_dir / TRAJ
    ref = fi.read_tum_trajectory_file(str(d / "freiburg1_xyz-groundtruth.txt"))
    est = fi.read_tum_trajectory_file(str(d / "freiburg1_xyz-rgbdslam.txt"))
    return sync.associate_trajectories(ref, est)


def _evo_numbers(em, ref, est, align: str) -> tuple[np.ndarray, dict]:
    est = copy.deepcopy(est)  # evo aligns in place
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {"ate": ape.get_statistic(em.StatisticsType.rmse)}
    for rel, key in ((em.PoseRelation.translation_part, "trans"), (em.PoseRelation.rotation_angle_deg, "rot_deg")):
        r = em.RPE(rel, delta=1, delta_unit=em.Unit.frames, all_pairs=True)
        r.process_data((ref, est))
        out[key] = r.get_statistic(em.StatisticsType.rmse)
        out[key + "_errors"] = r.error
    return ape.error, out


@pytest.mark.parametrize("which", ["kitti", "tum"])
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
def test_ate_rpe_equal_evo(which, align, request, evo):
    em = evo[0]
    ref, est = request.getfixturevalue(which)
    G, P = np.array(ref.poses_se3), np.array(est.poses_se3)
    P_in = P.copy()
    ape_err, ref_nums = _evo_numbers(em, ref, est, align)
    np.testing.assert_allclose(M.ate_errors(P, G, align).numpy(), ape_err, atol=1e-6, rtol=0)
    assert M.ate(P, G, align) == pytest.approx(ref_nums["ate"], abs=1e-6)
    r = M.rpe(torch.from_numpy(P), torch.from_numpy(G), delta=1, align=align)
    assert r["trans"] == pytest.approx(ref_nums["trans"], abs=1e-6)
    assert r["rot_deg"] == pytest.approx(ref_nums["rot_deg"], abs=1e-6)
    e = M.rpe_errors(P, G, delta=1, align=align)
    np.testing.assert_allclose(e["trans"].numpy(), ref_nums["trans_errors"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(e["rot_deg"].numpy(), ref_nums["rot_deg_errors"], atol=1e-6, rtol=0)
    np.testing.assert_array_equal(P, P_in)  # inputs are never modified


def test_rpe_non_consecutive_and_metre_deltas_equal_evo(kitti, evo):
    em = evo[0]
    ref, est = kitti
    G, P = np.array(ref.poses_se3), np.array(est.poses_se3)
    for kw, ours in (
        (dict(delta=5, delta_unit=em.Unit.frames, all_pairs=False), dict(delta=5)),
        (dict(delta=5, delta_unit=em.Unit.frames, all_pairs=True), dict(delta=5, all_pairs=True)),
        (dict(delta=10, delta_unit=em.Unit.meters), dict(delta=10, delta_unit="m")),
    ):
        r = em.RPE(em.PoseRelation.translation_part, **kw)
        r.process_data((ref, est))
        e = M.rpe_errors(P, G, align="none", **ours)
        np.testing.assert_array_equal(e["j"].numpy(), np.array(r.delta_ids))
        np.testing.assert_allclose(e["trans"].numpy(), r.error, atol=1e-6, rtol=0)


def test_reproduces_stored_evo_kitti_results(shared_dir, kitti):
    d = shared_dir / TRAJ / "evo_results"
    ref, est = kitti
    G, P = np.array(ref.poses_se3), np.array(est.poses_se3)
    ape_stats = json.loads((d / "orb_ape" / "stats.json").read_text())
    ape_err = np.load(d / "orb_ape" / "error_array.npz")
    assert "SE(3) Umeyama" in json.loads((d / "orb_ape" / "info.json").read_text())["title"]
    np.testing.assert_allclose(M.ate_errors(P, G, "se3").numpy(), ape_err, atol=1e-9, rtol=0)
    assert M.ate(P, G, "se3") == pytest.approx(ape_stats["rmse"], abs=1e-9)

    rpe_stats = json.loads((d / "orb_rpe" / "stats.json").read_text())
    rpe_err = np.load(d / "orb_rpe" / "error_array.npz")
    e = M.rpe_errors(P, G, delta=10, align="none", delta_unit="m")["trans"].numpy()
    # The stored run predates evo anchoring consecutive path pairs at pose 0 (1.38.0 does):
    # it lacks exactly the first pair, every other pair is identical.
    assert e.shape[0] == rpe_err.shape[0] + 1
    np.testing.assert_allclose(e[1:], rpe_err, atol=1e-9, rtol=0)
    assert float(np.sqrt(np.mean(e[1:] ** 2))) == pytest.approx(rpe_stats["rmse"], abs=1e-9)
    assert float(e[1:].max()) == pytest.approx(rpe_stats["max"], abs=1e-9)


# ----------------------------------------------------------------------------- VGGT AUC
def test_camera_auc_reproduces_vggt_fixture(shared_dir):
    fx = torch.load(shared_dir / "fixtures/vggt/vggt_auc_fixture.pt", weights_only=False)
    pe = M.camera_pair_errors(fx["pred_w2c_4x4"], fx["gt_w2c_4x4"])
    assert torch.equal(pe["i"], fx["pair_i1"]) and torch.equal(pe["j"], fx["pair_i2"])
    assert torch.allclose(pe["rot_deg"], fx["rel_rot_err_deg"], atol=1e-6, rtol=0)
    assert torch.allclose(pe["trans_deg"], fx["rel_trans_err_deg"], atol=1e-6, rtol=0)
    assert float((pe["rot_deg"] < 5).double().mean()) == pytest.approx(fx["racc5"], abs=1e-12)
    assert float((pe["trans_deg"] < 5).double().mean()) == pytest.approx(fx["tacc5"], abs=1e-12)
    auc = M.camera_auc(fx["pred_w2c_4x4"].numpy(), fx["gt_w2c_4x4"].numpy(), thresholds=(3, 5, 15, 30))
    for k in (3, 5, 15, 30):
        assert auc[f"auc@{k}"] == pytest.approx(fx["auc"][f"Auc_{k}"], abs=1e-12)
    assert set(M.camera_auc(fx["pred_w2c_4x4"], fx["gt_w2c_4x4"])) == {"auc@5", "auc@30"}


def test_auc_histogram_semantics_match_numpy():
    rng = np.random.default_rng(0)
    r = rng.uniform(0, 40, 200)
    r[:5] = [0.0, 1.0, 4.0, 5.0, 30.0]  # bin edges, including the closed last edge
    t = rng.uniform(0, 40, 200) * (rng.uniform(size=200) < 0.5)
    e = np.maximum(r, t)
    for k in (1, 5, 30):
        h, _ = np.histogram(e, bins=np.arange(k + 1))
        assert M.auc_from_errors(r, t, (k,))[f"auc@{k}"] == pytest.approx(np.mean(np.cumsum(h / e.size)), abs=1e-12)
    with pytest.raises(ValueError, match="whole degrees"):
        M.auc_from_errors(r, t, (2.5,))


def test_camera_identity_is_perfect_and_sign_ambiguity():
    g = torch.Generator().manual_seed(0)
    T = torch.eye(4, dtype=torch.float64).repeat(6, 1, 1)
    T[:, :3, 3] = torch.randn(6, 3, generator=g, dtype=torch.float64)
    res = M.camera_metrics(T, T)
    assert res["auc@5"] == 1.0 and res["auc@30"] == 1.0
    assert res["ate"] == pytest.approx(0, abs=1e-12) and res["rpe_trans"] == pytest.approx(0, abs=1e-12)
    assert res["rpe_rot"] == pytest.approx(0, abs=1e-12)
    # flipping every translation reverses each relative translation: direction error 0 (sign-ambiguous)
    F = T.clone()
    F[:, :3, 3] *= -1
    assert torch.allclose(M.camera_pair_errors(F, T)["trans_deg"], torch.zeros(15, dtype=torch.float64), atol=1e-6)
    with pytest.warns(RuntimeWarning, match="zero relative translation"):
        pe = M.camera_pair_errors(torch.eye(4).repeat(3, 1, 1), T[:3])
    assert torch.all(pe["trans_deg"] == 90.0)


def test_pose_metric_bad_input():
    T = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    T[:, 0, 3] = torch.arange(5.0)
    T[:, 1, 3] = torch.arange(5.0) ** 2
    with pytest.raises(ValueError, match="same number"):
        M.ate(T, T[:4])
    with pytest.raises(ValueError, match="same number of views"):
        M.camera_auc(T, T[:4])
    bad = T.clone()
    bad[3, 2, 2] = math.inf
    with pytest.raises(ValueError, match="non-finite"):
        M.rpe(bad, T)
    with pytest.raises(ValueError, match="at least 3"):
        M.ate(T[:2], T[:2], "sim3")
    assert M.ate(T[:2], T[:2], "none") == 0.0
    with pytest.raises(ValueError, match="selects no pose pairs"):
        M.rpe(T, T, delta=10)
    with pytest.raises(ValueError, match="positive integer"):
        M.rpe(T, T, delta=1.5)
    with pytest.raises(ValueError, match="shape"):
        M.ate(T[:, :2], T[:, :2])


# ----------------------------------------------------------------------------- WorldTrack
def test_apd_epe_tau_hand_computed():
    gt = np.zeros((4, 3))
    pred = np.array([[0.05, 0, 0], [0, 0.2, 0], [0, 0, 0.4], [0.7, 0, 0]])
    # errors 0.05, 0.2, 0.4, 0.7: within 0.1 -> 1/4, 0.3 -> 2/4, 0.5 -> 3/4, 1.0 -> 4/4
    assert M.apd(pred, gt) == pytest.approx(62.5)
    assert M.epe(pred, gt) == pytest.approx(0.3375)
    assert M.flow_tau(pred, gt) == pytest.approx(25.0)
    assert M.flow_tau(pred, gt, threshold=0.4) == pytest.approx(50.0)  # strict: 0.4 is not < 0.4
    assert M.apd(pred, gt, mask=np.array([0, 1, 1, 0])) == pytest.approx(62.5)
    assert M.apd(torch.from_numpy(pred), torch.from_numpy(gt), thresholds=(0.3,)) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="no points"):
        M.epe(pred, gt, mask=np.zeros(4))
    with pytest.raises(ValueError, match="equal shapes"):
        M.epe(pred[:3], gt)
    with pytest.raises(ValueError, match="non-finite"):
        M.epe(np.full((4, 3), np.nan), gt)


def test_worldtrack_points_scale_alignment_and_dynamic_subset():
    # 2 frames x 4 queries; queries 0-1 are static, 2-3 move (path length 1 m > 0.01 m)
    gt = np.zeros((2, 4, 3))
    gt[:, :, 2] = [1.0, 2.0, 3.0, 4.0]
    gt[1, 2:, 0] = 1.0
    pred = 0.5 * gt  # exact up to a global scale of 2
    pred[:, 3] += [0.0, 0.0, 0.1]  # 0.2 m error after re-scaling
    res = M.worldtrack_points(pred, gt, dynamic=np.array([False, False, True, True]))
    # reference numbers straight from the formulas, with numpy's median
    g = np.linalg.norm(gt.reshape(-1, 3), axis=1)
    p = np.linalg.norm(pred.reshape(-1, 3), axis=1)
    s = np.median(g) / np.median(p)
    assert res["scale"] == pytest.approx(s)
    err = np.linalg.norm(s * pred.reshape(-1, 3) - gt.reshape(-1, 3), axis=1)
    assert res["epe"] == pytest.approx(err.mean())
    assert res["apd"] == pytest.approx(100 * np.mean([(err < t).mean() for t in (0.1, 0.3, 0.5, 1.0)]))
    dyn = np.zeros((2, 4), bool)
    dyn[:, 2:] = True
    sd = np.median(g[dyn.ravel()]) / np.median(p[dyn.ravel()])
    assert res["scale_dynamic"] == pytest.approx(sd) and sd != pytest.approx(s)
    err_d = np.linalg.norm(sd * pred[dyn] - gt[dyn], axis=1)
    assert res["epe_dynamic"] == pytest.approx(err_d.mean())
    # the dynamic subset evaluation derives from GT path length is the one given here
    auto = dynamic_track_mask(torch.from_numpy(gt))[None].expand(2, 4).numpy()
    got = M.worldtrack_points(pred, gt, dynamic=auto)
    assert got["epe_dynamic"] == pytest.approx(res["epe_dynamic"]) and got["apd"] == pytest.approx(res["apd"])
    with pytest.raises(ValueError, match="dynamic subset is empty"):
        M.worldtrack_points(pred, gt, dynamic=np.zeros(4, bool))


def test_scene_flow_metrics_align_flow_independently():
    g = np.array([[0.0, 0, 0.05], [0.0, 0.3, 0], [1.0, 0, 0]])
    res = M.scene_flow_metrics(3.0 * g, g)
    assert res["scale"] == pytest.approx(1 / 3) and res["tau"] == 100.0 and res["epe"] == pytest.approx(0, abs=1e-12)
    with pytest.raises(ValueError, match="zero"):
        M.scene_flow_metrics(np.zeros((3, 3)), g)


# ----------------------------------------------------------------------------- depth
def test_depth_metrics_alignments():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])  # the 0 is invalid
    r = M.depth_metrics(2 * gt, gt, align="median")
    assert r["abs_rel"] == pytest.approx(0, abs=1e-12) and r["delta1"] == 1.0 and r["scale"] == pytest.approx(0.5)
    r = M.depth_metrics(0.5 * gt + 3, gt, align="scale_shift")
    assert (
        r["abs_rel"] == pytest.approx(0, abs=1e-9)
        and r["scale"] == pytest.approx(2)
        and r["shift"] == pytest.approx(-6)
    )
    pred = np.array([[1.0, 3.0], [4.0, 7.0]])  # rel errors 0, 0.5, 0 -> abs_rel 1/6, delta1 2/3
    r = M.depth_metrics(pred, gt, align="none")
    assert r["abs_rel"] == pytest.approx(1 / 6) and r["delta1"] == pytest.approx(2 / 3)
    r = M.depth_metrics(pred, gt, align="none", max_depth=3.0)
    assert r["abs_rel"] == pytest.approx(0.25) and r["delta1"] == pytest.approx(0.5)
    neg = M.depth_metrics(-pred, gt, align="none")  # negative depth is never an inlier
    assert neg["delta1"] == 0.0
    with pytest.raises(ValueError, match="no valid depth"):
        M.depth_metrics(pred, gt, mask=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="equal shapes"):
        M.depth_metrics(pred[:1], gt)
    with pytest.raises(ValueError, match="constant"):
        M.depth_metrics(np.ones((2, 2)), gt, align="scale_shift")


# ----------------------------------------------------------------------------- directions
def test_every_reported_metric_has_one_declared_direction():
    from uq4r.eval.diagnostics import DIAGNOSTIC_KEYS
    from uq4r.eval.directions import builtin_metric_names, higher_is_better
    from uq4r.eval.scoring import CAMERA_KEYS, DEPTH_KEYS, TRACK_KEYS

    reported = set(TRACK_KEYS) | set(CAMERA_KEYS) | set(DEPTH_KEYS) | set(DIAGNOSTIC_KEYS)
    assert reported == set(builtin_metric_names())
    assert higher_is_better("synthetic/flow_tau") and not higher_is_better("kubric/ate")
    with pytest.raises(KeyError, match="no declared direction"):
        higher_is_better("flow_taus")
