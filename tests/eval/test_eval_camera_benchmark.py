"""``uq4r eval --benchmark camera``: VGGT's AUC (pooled vs per sequence), CUT3R's evo ATE / RPE, the Sintel reader.

Expected numbers come from the definitions written out here, independently of uq4r.eval.metrics:
facebookresearch/vggt ``evaluation/test_co3d.py`` (pairs i < j, relative pose E_i inv(E_j), AUC =
mean cumulative 1-degree histogram of max(rot, trans); pairs of all sequences pooled into one AUC)
and CUT3R/CUT3R ``eval/relpose/evo_utils.py`` (evo APE / RPE after Sim(3) Umeyama, delta 1 frame,
per-sequence numbers averaged over sequences). The toy folder is written the way MPI-Sintel's own
I/O script writes its files (MPI-Sintel SDK ``sintel_io.py`` v1.0 by J. Wulff, copy read in
cianhwang/pyFusion ``sintel_io.py``: ``depth_write`` / ``cam_write``: the 4 bytes 'PIEH', then int32
width, int32 height, float32 depth row-major; or 'PIEH', 9 float64 intrinsics, 12 float64 3x4
world-to-camera).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from uq4r.eval import camera_benchmark as CB

TAG = b"PIEH"  # sintel_io.py TAG_CHAR; read as little-endian float32 it is 202021.25


# ----------------------------------------------------------------------------- independent definitions
def _rel(E: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(E)
    i, j = np.triu_indices(n, k=1)
    inv = np.linalg.inv(E[j])
    return i, j, E[i] @ inv


def vggt_pair_errors(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angle of R_gt^T R_pred and sign-ambiguous translation angle, degrees, all i < j pairs."""
    _, _, rp = _rel(pred)
    _, _, rg = _rel(gt)
    dR = np.transpose(rg[:, :3, :3], (0, 2, 1)) @ rp[:, :3, :3]
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)
    rot = np.degrees(np.arccos(cos))
    a, b = rg[:, :3, 3], rp[:, :3, 3]
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    c = np.where((na > 0) & (nb > 0), np.sum(a * b, axis=1) / np.maximum(na * nb, 1e-300), 0.0)
    ang = np.degrees(np.arccos(np.clip(c, -1, 1)))
    return rot, np.minimum(ang, 180 - ang)


def vggt_auc(rot: np.ndarray, trans: np.ndarray, thr: int) -> float:
    """VGGT calculate_auc_np: np.histogram over bins 0..thr of max(rot, trans), cumsum, mean."""
    e = np.maximum(rot, trans)
    h, _ = np.histogram(e, bins=np.arange(thr + 1))
    return float(np.mean(np.cumsum(h / len(e))))


def umeyama_sim3(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """y ~ s R x + t (Umeyama 1991), x/y (N, 3)."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    cov = yc.T @ xc / len(x)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / ((xc**2).sum() / len(x)))
    return R, my - s * R @ mx, s


def evo_ate_rpe(pred_w2c: np.ndarray, gt_w2c: np.ndarray) -> tuple[float, float, float]:
    """evo APE translation RMSE and RPE (delta 1, all pairs) translation / angle RMSE after Sim(3) alignment."""
    P, G = np.linalg.inv(pred_w2c), np.linalg.inv(gt_w2c)
    R, t, s = umeyama_sim3(P[:, :3, 3], G[:, :3, 3])
    A = P.copy()
    A[:, :3, :3] = R @ P[:, :3, :3]
    A[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    ate = float(np.sqrt(np.mean(np.sum((A[:, :3, 3] - G[:, :3, 3]) ** 2, axis=1))))
    E = np.linalg.inv(np.linalg.inv(G[:-1]) @ G[1:]) @ (np.linalg.inv(A[:-1]) @ A[1:])
    rt = float(np.sqrt(np.mean(np.sum(E[:, :3, 3] ** 2, axis=1))))
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return ate, rt, float(np.sqrt(np.mean(ang**2)))


def rot(a: float, axis: int) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    R = np.eye(3)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def w2c_from(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ centre
    return E


def trajectory(T: int, k: int) -> np.ndarray:
    """A general (non-collinear, rotating) camera path of T world-to-camera poses."""
    return np.stack(
        [
            w2c_from(rot(0.05 * t * (k + 1), 1) @ rot(0.02 * t, 0), np.array([0.3 * t, 0.05 * t * t, 0.1 * k * t]))
            for t in range(T)
        ]
    )


# ----------------------------------------------------------------------------- AUC aggregation
def test_auc_pooled_vs_per_sequence_on_vggt_fixture(shared_dir: Path) -> None:
    """VGGT's own AUCs of a 10-frame sequence + a perfect 4-frame one: pooled (VGGT) and per-sequence differ."""
    fx = torch.load(shared_dir / "fixtures/vggt/vggt_auc_fixture.pt", weights_only=True)
    seq_b = CB.score_camera_sequence(fx["pred_w2c_4x4"], fx["gt_w2c_4x4"])
    assert torch.allclose(seq_b["rot_deg"], fx["rel_rot_err_deg"], atol=1e-6, rtol=0)
    assert torch.allclose(seq_b["trans_deg"], fx["rel_trans_err_deg"], atol=1e-6, rtol=0)
    for k in (5, 30):
        assert seq_b[f"auc@{k}"] == pytest.approx(fx["auc"][f"Auc_{k}"], abs=1e-12)
    gt_a = torch.from_numpy(trajectory(4, 0))
    seq_a = CB.score_camera_sequence(gt_a, gt_a)  # perfect: 6 pairs with error 0, AUC 1
    per = {"a": seq_a, "b": seq_b}
    pooled = CB.aggregate_camera(per, "pooled")
    per_seq = CB.aggregate_camera(per, "per_sequence")
    for k in (5, 30):
        v = fx["auc"][f"Auc_{k}"]
        # AUC is a mean over pairs of a per-pair score, so pooling weights sequences by their pair counts
        assert pooled[f"auc@{k}"] == pytest.approx((6 * 1.0 + 45 * v) / 51, abs=1e-12)
        assert per_seq[f"auc@{k}"] == pytest.approx((1.0 + v) / 2, abs=1e-12)
        assert pooled[f"auc@{k}_per_sequence"] == per_seq[f"auc@{k}"]
        assert per_seq[f"auc@{k}_pooled"] == pooled[f"auc@{k}"]
    assert pooled["auc@30"] == pytest.approx(0.562091503, abs=1e-8)
    assert per_seq["auc@30"] == pytest.approx(0.751851852, abs=1e-8)
    assert pooled["num_pairs"] == 51 and pooled["num_sequences"] == 2


def test_auc_pooled_equals_histogram_of_all_pairs() -> None:
    """Random noisy poses on three sequences of different lengths: pooled = one VGGT histogram over all pairs."""
    rng = np.random.default_rng(3)
    per, rots, transs, aucs = {}, [], [], []
    for k, T in enumerate((3, 6, 9)):
        gt = trajectory(T, k)
        noisy = np.stack([w2c_from(rot(rng.normal(0, 0.05), 2) @ E[:3, :3], np.linalg.inv(E)[:3, 3]) for E in gt])
        noisy[:, :3, 3] += rng.normal(0, 0.05, (T, 3))
        r, t = vggt_pair_errors(noisy, gt)
        rots.append(r)
        transs.append(t)
        aucs.append(vggt_auc(r, t, 30))
        per[str(k)] = CB.score_camera_sequence(torch.from_numpy(noisy), torch.from_numpy(gt))
        assert per[str(k)]["auc@30"] == pytest.approx(aucs[-1], abs=1e-9)
    pooled = CB.aggregate_camera(per, "pooled")
    assert pooled["auc@30"] == pytest.approx(vggt_auc(np.concatenate(rots), np.concatenate(transs), 30), abs=1e-9)
    assert CB.aggregate_camera(per, "per_sequence")["auc@30"] == pytest.approx(np.mean(aucs), abs=1e-9)


# ----------------------------------------------------------------------------- ATE / RPE
def test_ate_rpe_follow_evo_sim3_and_skip_degenerate() -> None:
    rng = np.random.default_rng(1)
    gt = trajectory(7, 1)
    pred = gt.copy()
    pred[:, :3, 3] = 0.5 * pred[:, :3, 3] + rng.normal(0, 0.02, (7, 3))  # scaled and noisy
    s = CB.score_camera_sequence(torch.from_numpy(pred), torch.from_numpy(gt))
    ate, rt, rr = evo_ate_rpe(pred, gt)
    assert (s["ate"], s["rpe_trans"], s["rpe_rot"]) == pytest.approx((ate, rt, rr), rel=1e-9, abs=1e-12)
    # a predicted trajectory with coincident centres: evo raises, CUT3R leaves it out of the means
    flat = np.stack([w2c_from(E[:3, :3], np.zeros(3)) for E in gt])
    with pytest.warns(RuntimeWarning, match="left out"):
        d = CB.score_camera_sequence(torch.from_numpy(flat), torch.from_numpy(gt))
    assert math.isnan(d["ate"])
    agg = CB.aggregate_camera({"ok": s, "degenerate": d})
    assert agg["ate"] == pytest.approx(ate, rel=1e-9) and agg["num_sequences_aligned"] == 1


def test_static_camera_limits() -> None:
    gt = trajectory(6, 2)
    lim = CB.static_camera_trajectory_limits(torch.from_numpy(gt))
    c = np.linalg.inv(gt)[:, :3, 3]
    assert lim["ate"] == pytest.approx(float(np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1)))), rel=1e-12)
    c2w = np.linalg.inv(gt)
    rel = np.linalg.inv(c2w[:-1]) @ c2w[1:]  # the estimate has no motion, so the error is the GT step
    assert lim["rpe_trans"] == pytest.approx(float(np.sqrt(np.mean(np.sum(rel[:, :3, 3] ** 2, 1)))), rel=1e-12)


# ----------------------------------------------------------------------------- Sintel folder + CLI
def depth_write(path: Path, depth: np.ndarray) -> None:
    """sintel_io.py depth_write: 'PIEH', int32 width, int32 height, float32 row-major."""
    h, w = depth.shape
    with open(path, "wb") as f:
        f.write(TAG)
        np.array(w).astype(np.int32).tofile(f)
        np.array(h).astype(np.int32).tofile(f)
        depth.astype(np.float32).tofile(f)


def cam_write(path: Path, M: np.ndarray, N: np.ndarray) -> None:
    """sintel_io.py cam_write: 'PIEH', 3x3 float64 intrinsics, 3x4 float64 world-to-camera."""
    with open(path, "wb") as f:
        f.write(TAG)
        M.astype("float64").tofile(f)
        N.astype("float64").tofile(f)


def write_sintel(root: Path, names: tuple[str, ...], T: int = 5, H: int = 24, W: int = 40) -> dict[str, np.ndarray]:
    """MPI-Sintel training layout: final/<seq>/frame_%04d.png (from 1), depth/<seq>/*.dpt, camdata_left/<seq>/*.cam."""
    rng = np.random.default_rng(0)
    tr = root / "training"
    poses = {}
    for k, name in enumerate(names):
        for sub in ("final", "clean", "depth", "camdata_left"):
            (tr / sub / name).mkdir(parents=True, exist_ok=True)
        poses[name] = trajectory(T, k)
        for t in range(T):
            stem = f"frame_{t + 1:04d}"
            cv2.imwrite(str(tr / "final" / name / f"{stem}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
            depth_write(tr / "depth" / name / f"{stem}.dpt", rng.uniform(1, 90, (H, W)))
            M = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
            cam_write(tr / "camdata_left" / name / f"{stem}.cam", M, poses[name][t][:3])
    return poses


def test_cli_camera_benchmark_on_sintel_layout(tmp_path: Path) -> None:
    from uq4r.config import load_config
    from uq4r.eval.cli import main
    from uq4r.factory import create_model

    poses = write_sintel(tmp_path / "sintel", ("alley_2", "ambush_4", "alley_1"))  # alley_1: not in CUT3R's list
    outs = {}
    for auc in ("pooled", "per_sequence"):
        torch.manual_seed(0)
        out = tmp_path / f"out_{auc}"
        argv = ["uq4r_tiny", "--benchmark", "camera", "--data-root", str(tmp_path / "sintel"), "--out", str(out)]
        assert main([*argv, "--max-side", "56", "--device", "cpu", "--camera-auc", auc]) == 0
        outs[auc] = json.loads((out / "eval.json").read_text())
        assert (out / "eval.md").read_text().startswith("## Camera pose: sintel (2 sequences)")
    res = outs["pooled"]
    assert set(res) == {"untrained", "static_camera"}  # eval.json[method][dataset][key] + macro keys
    protocol = json.loads((tmp_path / "out_pooled" / "per_sequence.json").read_text())["protocol"]
    assert protocol["sequences"] == ["alley_2", "ambush_4"] and protocol["auc"] == "pooled"
    assert len(protocol["missing_sequences"]) == 12
    # the same model, rebuilt with the same seed, on the same resized frames
    torch.manual_seed(0)
    model = create_model(load_config("uq4r_tiny")).eval()
    seqs, _ = CB.read_benchmark_sequences(tmp_path / "sintel", "sintel", "camera", ("alley_2", "ambush_4"))
    rots, transs, aucs, ates = [], [], [], []
    for seq in seqs:
        gt = poses[seq.name]
        assert np.allclose(seq.gt_w2c.numpy(), gt, atol=1e-6)  # read back as written (float32 rounding)
        with torch.inference_mode():
            enc = model.encode(CB.load_sequence_images(seq, None, None, 56, 14)[None])
        pred = enc.camera_matrices()[0][0].double().numpy()
        r, t = vggt_pair_errors(pred, seq.gt_w2c.double().numpy())
        rots.append(r)
        transs.append(t)
        aucs.append([vggt_auc(r, t, k) for k in (5, 30)])
        ates.append(evo_ate_rpe(pred, seq.gt_w2c.double().numpy())[0])
    for n, k in enumerate((5, 30)):
        pooled = vggt_auc(np.concatenate(rots), np.concatenate(transs), k)
        assert res["untrained"][f"auc@{k}"] == pytest.approx(pooled, abs=1e-6)
        assert outs["per_sequence"]["untrained"][f"auc@{k}"] == pytest.approx(np.mean([a[n] for a in aucs]), abs=1e-6)
    assert res["untrained"]["sintel"]["ate"] == pytest.approx(np.mean(ates), rel=1e-4)
    # static camera: relative translations are 0 -> 90 degrees -> AUC 0; ATE = RMS spread of GT centres
    assert res["static_camera"]["auc@30"] == 0.0
    spread = [
        np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1)))
        for c in (np.linalg.inv(poses[n])[:, :3, 3] for n in ("alley_2", "ambush_4"))
    ]
    assert res["static_camera"]["ate"] == pytest.approx(np.mean(spread), rel=1e-5)


def test_adt_npz_cameras(tmp_path: Path) -> None:
    """TAPVid-3D npz: cameras from extrinsics_w2c; a file without them is skipped with a warning."""
    ok, jpeg = cv2.imencode(".jpg", np.full((28, 28, 3), 128, np.uint8))
    assert ok
    frames = np.array([jpeg.tobytes()] * 4)  # fixed-width bytes: loads without pickle
    np.savez(tmp_path / "seq_b.npz", images_jpeg_bytes=frames, extrinsics_w2c=trajectory(4, 1))
    np.savez(tmp_path / "seq_a.npz", images_jpeg_bytes=frames)
    assert CB.detect_dataset(tmp_path) == "adt"
    with pytest.warns(UserWarning, match="no 'extrinsics_w2c'"):
        seqs, missing = CB.read_benchmark_sequences(tmp_path, "adt", "camera")
    assert [s.name for s in seqs] == ["seq_b"] and missing == []
    assert np.allclose(seqs[0].gt_w2c.numpy(), trajectory(4, 1))
    assert CB.load_sequence_images(seqs[0], None, None, 28, 14).shape == (4, 3, 28, 28)
    depth = np.random.default_rng(0).uniform(0.5, 5, (4, 28, 28)).astype(np.float32)
    np.savez(tmp_path / "seq_a.npz", images_jpeg_bytes=frames, depth_map=depth)  # depth without cameras
    with pytest.warns(UserWarning, match="no 'depth_map'"):
        seqs, _ = CB.read_benchmark_sequences(tmp_path, "adt", "depth")
    assert [s.name for s in seqs] == ["seq_a"] and np.array_equal(seqs[0].depth_maps.numpy(), depth)


def test_adt_frames_as_an_object_array_read_without_running_code(tmp_path):
    """A re-export with images_jpeg_bytes as an object array: the restricted unpickler returns the bytes."""
    from uq4r.eval.camera_benchmark import _object_member

    ok, buf = cv2.imencode(".jpg", np.full((8, 8, 3), 200, np.uint8))
    frames = np.empty(3, dtype=object)
    for i in range(3):
        frames[i] = buf.tobytes()
    np.savez(tmp_path / "a.npz", images_jpeg_bytes=frames, extrinsics_w2c=np.eye(4)[None].repeat(3, 0))
    out = _object_member(tmp_path / "a.npz", "images_jpeg_bytes")
    assert len(out) == 3 and all(bytes(b) == buf.tobytes() for b in out)
