"""Long inputs stream: frames read per window, outputs written per chunk, equal to the in-memory path."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from uq4r.io.export import load_predictions, read_ply
from uq4r.predict import Predictor, main, open_frames, read_input_frames, write_outputs
from uq4r.predict.windows import WindowStream, predict_windows


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A 10-frame 64 x 48 MJPG clip of a square moving right over noise (frame k has brightness tag k)."""
    path = tmp_path_factory.mktemp("vid") / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (64, 48))
    g = np.random.default_rng(0)
    bg = g.integers(0, 200, (48, 64, 3), dtype=np.uint8)
    for k in range(10):
        f = bg.copy()
        f[10:30, 4 + 3 * k : 24 + 3 * k] = 255
        w.write(f)
    w.release()
    return path


def test_frame_source_reads_windows_forward_and_matches_the_whole_read(video):
    full, idx, orig = read_input_frames(video, max_side=56, frames=slice(1, 10, 2))
    src = open_frames(video, max_side=56, frames=slice(1, 10, 2))
    assert len(src) == 5 and src.indices.tolist() == [1, 3, 5, 7, 9] == idx.tolist()
    assert src.original_size == orig == (48, 64) and src.image_size == tuple(full.shape[-2:]) == (42, 56)
    for a, b in ((0, 3), (1, 4), (2, 5)):  # overlapping windows, forward
        torch.testing.assert_close(src.read(a, b), full[a:b], atol=0, rtol=0)
        assert len(src._buffer) == b - a  # frames before the window are dropped
    torch.testing.assert_close(src.read(0, 2), full[0:2], atol=0, rtol=0)  # going back reopens the video
    with pytest.raises(ValueError, match="outside"):
        src.read(3, 9)
    src.close()


class CountingSource:
    """A frame source that records every read (a, b)."""

    def __init__(self, frames):
        self.frames, self.reads = frames, []

    def __len__(self):
        return self.frames.shape[0]

    def read(self, a, b):
        self.reads.append((a, b))
        return self.frames[a:b]


def test_stream_holds_one_window_and_equals_the_merged_prediction(video):
    frames, _, _ = read_input_frames(video, max_side=28)
    p = Predictor("uq4r_tiny", device="cpu", track_grid=2, flow_stride=2, precision="fp32", window=4, window_overlap=2)
    sizes = []
    orig = p.predict

    def spy(x, **kw):
        sizes.append(x.shape[0])
        return orig(x, **kw)

    p.predict = spy  # type: ignore[method-assign]
    src = CountingSource(frames)
    stream = WindowStream(p, src, 4, 2)
    chunks = list(stream)
    assert src.reads == [(0, 4), (2, 6), (4, 8), (6, 10)] and max(sizes) == 4
    # each chunk's frames are final when handed out: the window's frames but its last (its flow comes next)
    assert [(c["start"], c["depth"].shape[0]) for c in chunks] == [(0, 3), (3, 2), (5, 2), (7, 3)]
    merged = predict_windows(p, frames, 4, 2)
    for k in ("depth", "extrinsics_w2c", "tracks_2d", "flow", "motion_mask", "flow_pairs"):
        np.testing.assert_array_equal(np.concatenate([c[k] for c in chunks]), merged[k], err_msg=k)
    np.testing.assert_array_equal(merged["extrinsics_w2c"][0], np.eye(4, dtype=np.float32))


def test_cli_streams_a_video_into_the_same_outputs(tmp_path, video):
    out = tmp_path / "o"
    args = ["--config", "uq4r_tiny", "--max-side", "28", "--track-grid", "2", "--flow-stride", "2"]
    args += ["--window", "4", "--window-overlap", "2", "--precision", "fp32", "--threads", "1", "--no-progress"]
    torch.manual_seed(0)
    assert main([str(video), "--out", str(out), *args, "--seed", "0"]) == 0
    pred = load_predictions(out)
    assert pred["windows"].tolist() == [[0, 4], [2, 6], [4, 8], [6, 10]]
    assert pred["frame_indices"].tolist() == list(range(10)) and pred["original_size"].tolist() == [48, 64]
    # the same model in memory: identical arrays
    torch.manual_seed(0)
    p = Predictor("uq4r_tiny", device="cpu", track_grid=2, flow_stride=2, precision="fp32", window=4, window_overlap=2)
    frames, _, _ = read_input_frames(video, max_side=28)
    ref = p.predict_video(frames)
    for k in ("images", "depth", "depth_conf", "extrinsics_w2c", "intrinsics", "tracks_3d", "flow", "window_sim3"):
        np.testing.assert_allclose(pred[k], ref[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # the chunked writer and the one-shot writer give the same files
    one = tmp_path / "one"
    one.mkdir()
    ref["frame_indices"] = pred["frame_indices"]
    ref["original_size"] = pred["original_size"]
    summary = write_outputs(ref, one, p.options)
    meta = json.loads((out / "meta.json").read_text())
    # clouds: per chunk the same rule (so the counts differ from one pass only through each chunk's percentile)
    static = read_ply(out / "points" / "static_fused.ply")
    dyn = sum(read_ply(out / "points" / f"dynamic_{t:04d}.ply")["points"].shape[0] for t in range(10))
    assert static["points"].shape[0] == meta["static_points"] and dyn == meta["dynamic_points"]
    assert static["points"].shape[0] + dyn > 0 and np.isfinite(static["points"]).all()
    assert read_ply(one / "points" / "static_fused.ply")["points"].shape[0] == summary["static_points"]
    assert meta["frames"] == 10 == summary["frames"] and meta["intrinsics"] == "predicted"
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"depth_{t:04d}.png" for t in range(10)]
    cap = cv2.VideoCapture(str(out / "tracks.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 10
    assert not list(out.glob(".npz-parts"))


@pytest.mark.slow
def test_long_input_defaults(tmp_path, video, capsys):
    """More frames than one window and no --max-side: the long-input size and depth grid, said in the plan line."""
    out = tmp_path / "long"
    args = ["--config", "uq4r_tiny", "--track-grid", "2", "--window", "6", "--window-overlap", "2", "--threads", "1"]
    assert main([str(video), "--out", str(out), *args]) == 0
    err = capsys.readouterr().err
    assert "long input: --max-side 252" in err and "depth 12,500 points per frame" in err
    assert "ETA" in err and "10/10 frames" in err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["max_side"] == 252 and meta["options"]["depth_points"] == 12_500
