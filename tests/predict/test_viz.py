"""Pictures: depth colour maps, track drawings, mask overlays, trajectory plot, montage and MP4."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from uq4r.predict.viz import (
    colorize_depth,
    draw_tracks,
    overlay_mask,
    overview,
    plot_trajectory_topdown,
    track_colors,
    write_video,
)


def test_colorize_depth_near_is_warm_and_invalid_black():
    d = np.tile(np.linspace(1, 10, 32), (8, 1))
    d[0, 0] = 0  # invalid
    d[0, 1] = np.nan
    img = colorize_depth(d)
    assert img.shape == (8, 32, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == [0, 0, 0] and img[0, 1].tolist() == [0, 0, 0]
    near, far = img[4, 2].astype(int), img[4, -1].astype(int)
    assert near[0] > near[2] and far[2] > far[0]  # turbo: near red, far blue
    # a shared range keeps colours comparable
    assert (colorize_depth(d, vmin=1, vmax=10)[4, 5] == colorize_depth(d * 1.0, vmin=1, vmax=10)[4, 5]).all()
    assert (colorize_depth(np.zeros((3, 3))) == 0).all()
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        colorize_depth(np.zeros((2, 3, 3)))


def test_draw_tracks_marks_visible_dots_and_tails():
    frame = np.zeros((40, 60, 3), np.uint8)
    tracks = np.array([[[10.0, 10.0], [50.0, 30.0], [200.0, 5.0]], [[20.0, 10.0], [50.0, 30.0], [np.nan, 5.0]]])
    vis = np.array([[True, True, True], [True, False, True]])
    cols = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    img = draw_tracks(frame, tracks, vis, 1, cols, radius=2)
    assert img[10, 20].tolist() == [255, 0, 0]  # visible dot filled
    assert img[10, 15].tolist() == [255, 0, 0]  # tail from (10,10) to (20,10)
    assert img[30, 50].tolist() == [0, 0, 0] and img[30, 52].tolist() == [0, 255, 0]  # occluded: a ring
    assert (frame == 0).all()  # input untouched; off-image and NaN points are dropped silently
    with pytest.raises(ValueError, match="visibility"):
        draw_tracks(frame, tracks, vis[:, :2], 0)
    with pytest.raises(ValueError, match="t must"):
        draw_tracks(frame, tracks, vis, 2)
    assert track_colors(7).shape == (7, 3) and len({tuple(c) for c in track_colors(7)}) == 7


def test_overlay_mask_only_changes_masked_pixels():
    frame = np.full((20, 30, 3), 100, np.uint8)
    mask = np.zeros((10, 15), bool)
    mask[:5, :5] = True  # a coarser grid is upsampled by nearest neighbour
    out = overlay_mask(frame, mask, color=(255, 0, 0), alpha=0.5)
    assert out[:10, :10, 0].min() > 100 and (out[10:, :] == 100).all() and (out[:, 10:] == 100).all()
    with pytest.raises(ValueError, match="alpha"):
        overlay_mask(frame, mask, alpha=2)


def test_trajectory_plot_and_video(tmp_path):
    T = 5
    E = np.tile(np.eye(4), (T, 1, 1))
    E[:, 0, 3] = -np.arange(T) * 0.1  # camera moves along +x
    img = plot_trajectory_topdown(E, tmp_path / "traj.png")
    assert img.ndim == 3 and img.shape[2] == 3 and cv2.imread(str(tmp_path / "traj.png")) is not None
    with pytest.raises(ValueError, match="extrinsics_w2c"):
        plot_trajectory_topdown(E[:, :3])
    frames = [np.full((24, 32, 3), 40 * i, np.uint8) for i in range(T)]
    write_video(tmp_path / "v.mp4", frames, fps=5)
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 32 and n == T
    cap.release()
    with pytest.raises(ValueError, match="frames\\[1\\]"):
        write_video(tmp_path / "w.mp4", [frames[0], frames[1][:10]])
    m = overview([("a", frames[1]), ("b", frames[2][:12])], columns=2)
    assert m.shape == (24, 64, 3)
