"""`uq4r view`: headless viser server starts, the scene is populated from a predict folder, it stops."""

from __future__ import annotations

import socket
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from uq4r.io.export import save_predictions, write_ply


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _make_folder(tmp_path: Path) -> Path:
    from test_export import _fake  # the documented-keys stand-in shared with the export tests

    pred = _fake(T=3)
    g = np.random.default_rng(0)
    pred["tracks_3d"] = g.normal(size=pred["tracks_3d"].shape).astype(np.float32)
    pred["track_visibility"][:] = True
    pred["intrinsics"][:, 0, 0] = pred["intrinsics"][:, 1, 1] = 20.0
    out = tmp_path / "pred"
    (out / "points").mkdir(parents=True)
    save_predictions(out / "predictions.npz", pred)
    write_ply(
        out / "points" / "static_fused.ply", g.normal(size=(100, 3)), g.integers(0, 255, (100, 3), dtype=np.uint8)
    )
    for t in range(3):
        write_ply(out / "points" / f"dynamic_{t:04d}.ply", g.normal(size=(10, 3)), np.zeros((10, 3), np.uint8))
    return out


def test_viewer_serves_scene_headless(tmp_path):
    pytest.importorskip("viser", reason="optional extra 'viewer' (viser) is not installed")
    from uq4r.apps.viewer import serve

    port = _free_port()
    server, h = serve(_make_folder(tmp_path), host="127.0.0.1", port=port, verbose=False)
    try:
        assert len(h["cameras"]) == 3 and len(h["dynamic"]) == 3 and len(h["tracks"]) == 3
        assert h["static"].points.shape == (100, 3)
        assert h["tracks"][2].points.shape == (2 * 5, 2, 3)  # 5 tracks x 2 steps up to frame 2
        assert [d.visible for d in h["dynamic"]] == [True, False, False]
        h["slider"].value = 2
        assert [d.visible for d in h["dynamic"]] == [False, False, True]
        assert urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).status == 200
    finally:
        server.stop()


def test_view_command_errors(tmp_path, capsys, monkeypatch):
    from uq4r.apps import viewer

    try:
        viewer.require_viser()
    except ImportError:
        pass
    else:
        assert viewer.main([str(tmp_path)]) == 1
        assert "no predictions.npz" in capsys.readouterr().err

    def missing():
        raise ImportError("the 3D viewer needs the optional package 'viser': pip install 'uq4r[viewer]'")

    monkeypatch.setattr(viewer, "require_viser", missing)
    assert viewer.main([str(tmp_path)]) == 1
    assert "pip install 'uq4r[viewer]'" in capsys.readouterr().err


def _angles_from_axis(position: np.ndarray, look_at: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Angle (rad) between the viewing axis position -> look_at and the ray to each point (N,)."""
    axis = (look_at - position) / np.linalg.norm(look_at - position)
    rays = pts - position
    return np.arccos(np.clip(rays @ axis / np.linalg.norm(rays, axis=-1), -1.0, 1.0))


def test_initial_view_frames_every_point_and_camera_and_fills_the_view():
    """The initial camera sees every point inside its field of view, and the scene is not a speck in it."""
    from uq4r.apps.viewer import initial_view

    g = np.random.default_rng(3)
    pts = g.normal(size=(2000, 3)) * [2.0, 0.5, 1.0] + [0.0, 0.0, 6.0]  # a scene ~6 m in front of camera 0
    centres = np.array([[0.0, 0.0, 0.0], [0.8, -0.1, 0.3], [1.6, -0.2, 0.5]])
    v = initial_view(pts, centres, fov_deg=50.0, quantile=0.0)
    everything = np.concatenate([pts, centres])
    ang = _angles_from_axis(v["position"], v["look_at"], everything)
    half = np.deg2rad(50.0) / 2
    assert ang.max() < half  # all points and camera centres inside the vertical field of view
    assert ang.max() > 0.45 * half  # and they fill it: the default viewer camera left the scene ~100 px wide
    depth = (everything - v["position"]) @ (
        (v["look_at"] - v["position"]) / np.linalg.norm(v["look_at"] - v["position"])
    )
    assert v["near"] < depth.min() and depth.max() < v["far"]  # nothing clipped by the near / far planes
    assert v["position"][2] < centres[:, 2].min() and v["position"][1] < 0  # behind camera 0 and above it (-y up)
    np.testing.assert_allclose(v["up"], [0.0, -1.0, 0.0])
    # the robust default ignores a stray far point instead of shrinking the scene to frame it
    robust = initial_view(np.concatenate([pts, [[0.0, 0.0, 500.0]]]), centres)
    assert np.linalg.norm(robust["position"] - robust["look_at"]) < 2 * np.linalg.norm(v["position"] - v["look_at"])
    with pytest.raises(ValueError, match="at least one finite"):
        initial_view(np.full((3, 3), np.nan), np.zeros((0, 3)))


def test_served_scene_sets_the_initial_camera(tmp_path):
    pytest.importorskip("viser", reason="optional extra 'viewer' (viser) is not installed")
    from uq4r.apps.viewer import serve

    server, h = serve(_make_folder(tmp_path), host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        np.testing.assert_allclose(np.asarray(server.initial_camera.position), h["view"]["position"], rtol=1e-5)
        np.testing.assert_allclose(np.asarray(server.initial_camera.look_at), h["view"]["look_at"], rtol=1e-5)
        pts = h["static"].points
        ang = _angles_from_axis(h["view"]["position"], h["view"]["look_at"], pts.astype(np.float64))
        assert np.quantile(ang, 0.98) < h["view"]["fov"] / 2
    finally:
        server.stop()


def test_view_help_shows_the_defaults(capsys):
    from uq4r.apps import viewer

    with pytest.raises(SystemExit) as done:
        viewer.main(["--help"])
    out = capsys.readouterr().out
    assert done.value.code == 0
    assert "default: 0.0.0.0" in out and "default: 8080" in out and "default: 300000" in out
