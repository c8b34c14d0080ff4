"""`uq4r view`: headless viser server starts, the scene is populated from a predict folder, it stops."""

from __future__ import annotations

import socket
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from uq4r.export import save_predictions, write_ply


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
    from uq4r.viewer import serve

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
    from uq4r import viewer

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
