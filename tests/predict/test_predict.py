"""`uq4r predict` end to end on the shared room frames, the Predictor API, checkpoints and bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from uq4r import geometry
from uq4r.io.export import NPZ_KEYS, load_predictions, read_ply
from uq4r.predict import PredictOptions, Predictor, main, parse_frame_slice, read_input_frames

ARGS = [
    "--config",
    "uq4r_tiny",
    "--max-side",
    "56",
    "--frames",
    "0:4",
    "--track-grid",
    "4",
    "--flow-stride",
    "2",
    "--no-progress",
]
SMALL = [
    "--config",
    "uq4r_tiny",
    "--max-side",
    "28",
    "--frames",
    "0:2",
    "--track-grid",
    "2",
    "--flow-stride",
    "2",
    "--no-progress",
]


@pytest.fixture(scope="module")
def room(shared_dir) -> Path:
    p = Path(shared_dir) / "data" / "room" / "rgb"
    if not p.is_dir():
        pytest.skip(f"room frames not found at {p}")
    return p


@pytest.fixture(scope="module")
def predicted(room, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pred") / "room"
    assert main([str(room), "--out", str(out), *ARGS]) == 0
    return out


def test_cli_writes_every_documented_file(predicted):
    T = 4
    names = {p.relative_to(predicted).as_posix() for p in predicted.rglob("*") if p.is_file()}
    expected = {
        "predictions.npz",
        "meta.json",
        "tracks.mp4",
        "trajectory.png",
        "overview.png",
        "points/static_fused.ply",
        ".uq4r-output",
    }  # the marker that lets a later --overwrite replace the folder
    expected |= {f"points/dynamic_{t:04d}.ply" for t in range(T)}
    for sub in ("tracks", "depth", "motion"):
        expected |= {f"{sub}/{sub}_{t:04d}.png" for t in range(T)}
    assert names == expected
    assert not list(predicted.parent.glob(".room.*")), "temp folder left behind"
    meta = json.loads((predicted / "meta.json").read_text())
    assert meta["frames"] == T and meta["image_size"] == [42, 56] and meta["config"] == "uq4r_tiny"


def test_npz_keys_and_shapes_match_docs(predicted):
    pred = load_predictions(predicted)  # checks against NPZ_KEYS
    T, H, W, Q = 4, 42, 56, 16
    assert set(pred) == set(NPZ_KEYS)
    assert pred["extrinsics_w2c"].shape == (T, 4, 4) and pred["intrinsics"].shape == (T, 3, 3)
    assert pred["depth"].shape == (T, H, W) and pred["depth_conf"].shape == (T, H, W)
    assert pred["tracks_3d"].shape == (T, Q, 3) and pred["tracks_2d"].shape == (T, Q, 2)
    assert pred["track_visibility"].shape == (T, Q) and pred["track_visibility"].dtype == bool
    assert pred["flow"].shape == (T, H // 2, W // 2, 3) and pred["motion_mask"].shape == (T, H // 2, W // 2)
    assert pred["frame_indices"].tolist() == [0, 1, 2, 3] and pred["original_size"].tolist() == [350, 434]
    assert pred["flow_pairs"].tolist() == [[0, 1], [1, 2], [2, 3], [3, 2]]
    np.testing.assert_allclose(pred["extrinsics_w2c"][:, 3], np.tile([0, 0, 0, 1], (T, 1)))
    R = pred["extrinsics_w2c"][:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (T, 1, 1)), atol=1e-4)
    assert (pred["depth_conf"] >= 1).all()
    # the docs page lists every key
    doc = (Path(__file__).resolve().parents[2] / "docs" / "predict.md").read_text()
    assert all(f"`{k}`" in doc for k in NPZ_KEYS)


def test_ply_files_parse_and_match_npz(predicted):
    pred = load_predictions(predicted)
    static = read_ply(predicted / "points" / "static_fused.ply")
    dyn = [read_ply(predicted / "points" / f"dynamic_{t:04d}.ply") for t in range(4)]
    n_dyn = sum(d["points"].shape[0] for d in dyn)
    meta = json.loads((predicted / "meta.json").read_text())
    assert static["points"].shape[0] == meta["static_points"] and n_dyn == meta["dynamic_points"]
    assert static["points"].shape[0] + n_dyn > 0
    for d in [static, *dyn]:
        assert d["points"].dtype == np.float32 and d["colors"].dtype == np.uint8 and np.isfinite(d["points"]).all()
        assert d["colors"].shape == d["points"].shape and d["confidence"].shape == (d["points"].shape[0],)
    # confidence filtering: nothing below the 30th percentile of depth confidence survives
    thr = np.percentile(pred["depth_conf"], 30)
    assert min(float(d["confidence"].min()) for d in [static, *dyn] if d["points"].size) >= thr - 1e-6


def test_mp4_and_pictures_open(predicted):
    cap = cv2.VideoCapture(str(predicted / "tracks.mp4"))
    assert cap.isOpened()
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 4 and frames[0].shape == (42, 56, 3)
    img = cv2.imread(str(predicted / "depth" / "depth_0000.png"))
    assert img is not None and img.shape == (42, 56, 3)
    assert cv2.imread(str(predicted / "trajectory.png")) is not None


def test_predictor_products_match_direct_queries(room):
    frames, _, _ = read_input_frames(room, max_side=42, frames=slice(0, 3))
    H, W = frames.shape[-2:]
    assert (H, W) == (28, 42)
    p = Predictor("uq4r_tiny", device="cpu", track_grid=2, flow_stride=3, precision="fp32")  # exact: fp32
    pred = p.predict(frames)
    model = p.model
    with torch.no_grad():
        enc = model.encode(frames[None])
        d1 = model.query_dense(enc, s=1, t=1)
        w2c, K = enc.camera_matrices()
        uv = geometry.pixel_to_normalized(torch.as_tensor(pred["track_queries"]), H, W)[None]
        tr = model.query(enc, uv, 0, 2)
        fl = model.query_dense(enc, s=2, t=1, stride=3)  # last frame: the reverse pair
    np.testing.assert_allclose(pred["depth"][1], d1.depth[0].numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pred["extrinsics_w2c"], w2c[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(pred["intrinsics"], K[0].numpy(), atol=1e-4)
    np.testing.assert_allclose(pred["tracks_3d"][2], tr.point[0].numpy(), rtol=1e-4, atol=1e-5)
    px = geometry.normalized_to_pixel(tr.corr[0], H, W).numpy()
    np.testing.assert_allclose(pred["tracks_2d"][2], px, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(pred["flow"][2], fl.flow[0].numpy(), rtol=1e-4, atol=1e-5)
    # grid queries sit at cell centres of a 2 x 2 partition
    np.testing.assert_allclose(pred["track_queries"], [[10, 6.5], [31, 6.5], [10, 20.5], [31, 20.5]])
    with pytest.raises(ValueError, match="multiple of the patch size"):
        p.predict(torch.rand(2, 3, 40, 56))
    with pytest.raises(ValueError, match="track_points"):
        p.predict(frames, track_points=np.zeros((3, 3)))


def test_chunking_respects_memory_budget(room):
    """At the paper's scale (504 px, 32 frames) the chunk keeps estimate * chunk under the budget, and the
    predictor never sends the model more queries than that chunk."""
    p = Predictor("uq4r_tiny", device="cpu", memory_budget_mb=512)
    per = p.bytes_per_query((378, 504))
    enc_bytes = 32 * 64 * (108 * 144 + 54 * 72 + 27 * 36 * 2) * 4 + 32 * 27 * 36 * 64 * 4
    c = p.chunk_size((378, 504), enc_bytes)
    assert 1 <= c <= p.model.chunk_size and enc_bytes + c * per <= 512 * 2**20
    assert c == min(p.model.chunk_size, (512 * 2**20 - enc_bytes) // per)
    with pytest.raises(ValueError, match="memory budget"):
        Predictor("uq4r_tiny", device="cpu", memory_budget_mb=150).chunk_size((378, 504), enc_bytes)
    # the actual calls on a small clip with a tiny budget
    frames, _, _ = read_input_frames(room, max_side=28, frames=slice(0, 2))
    small = Predictor("uq4r_tiny", device="cpu", memory_budget_mb=1.5, track_grid=2, flow_stride=2)
    sizes = []
    orig = small.model.query

    def spy(enc, uv, s, t, chunk_size=None, heads=None):
        sizes.append(uv.shape[1])
        return orig(enc, uv, s, t, chunk_size=chunk_size, heads=heads)

    small.model.query = spy
    small.predict(frames)
    from uq4r.runtime.precision import inference_precision

    with torch.inference_mode(), inference_precision(small.dtype, "cpu", small.model):
        enc = small.model.encode(frames[None])  # in the predictor's precision: a bf16 pyramid is half the bytes
    eb = sum(x.numel() * x.element_size() for x in enc.pyramid) + enc.targets.numel() * enc.targets.element_size()
    limit = small.chunk_size(tuple(frames.shape[-2:]), eb)
    assert max(sizes) <= limit < 2 * frames.shape[-2] * frames.shape[-1], (max(sizes), limit)
    assert len(sizes) > 3  # depth and flow really were split
    assert 0 in sizes  # the one probe per head that learns which head gives which output


@pytest.mark.slow
def test_checkpoint_round_trip_and_mismatch(tmp_path, room):
    from uq4r.factory import create_model
    from uq4r.io.checkpoint import save_model_checkpoint
    from uq4r.io.state_dict import CheckpointError

    torch.manual_seed(1)
    model = create_model("uq4r_tiny")
    ckpt = save_model_checkpoint(model, tmp_path / "tiny.pt")
    frames, _, _ = read_input_frames(room, max_side=28, frames=slice(0, 2))
    pb = Predictor.from_checkpoint(ckpt, device="cpu", track_grid=2, flow_stride=2)
    pc = Predictor(str(ckpt), device="cpu")  # a path is recognised as a checkpoint
    for k, v in model.state_dict().items():
        assert torch.equal(pb.model.state_dict()[k], v) and torch.equal(pc.model.state_dict()[k], v), k
    a = Predictor(model, device="cpu", track_grid=2, flow_stride=2).predict(frames)
    b = pb.predict(frames)
    for k in ("depth", "tracks_3d", "extrinsics_w2c", "flow"):
        np.testing.assert_array_equal(a[k], b[k])
    # the same weights loaded into another config fail, naming the mismatched keys
    with pytest.raises(CheckpointError, match=r"wrong shapes .*checkpoint \(") as err:
        Predictor.from_checkpoint(ckpt, config=create_model("uq4r_tiny", dim=32).config)
    assert "loaded into config" in str(err.value)
    # a checkpoint whose weights come from another config than the one it records
    other = create_model("uq4r_tiny", **{"decoder.num_blocks": 2})
    torch.save({"state_dict": other.state_dict(), "config_yaml": _yaml(model)}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="missing keys"):
        Predictor.from_checkpoint(tmp_path / "bad.pt")


def _yaml(model) -> str:
    from omegaconf import OmegaConf

    return OmegaConf.to_yaml(model.config, resolve=True)


def _run_fail(argv, capsys, code: int = 2) -> str:
    """Run predict expecting exit ``code`` (2: user error, 1: a failure on the way); returns its one-line stderr."""
    assert main(argv) == code
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_bad_inputs_fail_clearly_and_leave_nothing(tmp_path, capsys, room):
    out = tmp_path / "out"
    base = ["--out", str(out), *ARGS]
    err = _run_fail([str(tmp_path / "missing.mp4"), *base], capsys)
    assert "input not found" in err and "missing.mp4" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    assert "no images" in _run_fail([str(empty), *base], capsys)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "0.png"), np.zeros((28, 42, 3), np.uint8))
    cv2.imwrite(str(mixed / "1.png"), np.zeros((30, 42, 3), np.uint8))
    err = _run_fail([str(mixed), *base], capsys)
    assert "differ in size" in err and "0.png" in err and "1.png" in err
    bad_video = tmp_path / "corrupt.mp4"
    bad_video.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 4)
    err = _run_fail([str(bad_video), *base], capsys)
    assert "corrupt.mp4" in err and ("cannot open video" in err or "could not decode" in err)
    bad_img = tmp_path / "badimg"
    bad_img.mkdir()
    (bad_img / "0.png").write_bytes(b"not a png")
    assert "0.png" in _run_fail([str(bad_img), *base], capsys)
    err = _run_fail([str(room), "--out", str(out), "--checkpoint", str(tmp_path / "nope.pt"), "--no-progress"], capsys)
    assert "checkpoint not found" in err
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


def test_interrupted_write_leaves_no_complete_looking_output(tmp_path, room, monkeypatch, capsys):
    import uq4r.predict.cli as mod  # the CLI's own reference: where a patch must go

    real = mod.PredictionWriter.close

    def broken(self, static):
        real(self, static)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(mod.PredictionWriter, "close", broken)
    out = tmp_path / "res"
    err = _run_fail([str(room), "--out", str(out), *SMALL], capsys, code=1)
    assert "disk full" in err
    assert not out.exists() and not list(tmp_path.glob(".res.*"))
    # an existing folder is kept unless --overwrite, and survives a failed overwrite
    out.mkdir()
    (out / "keep.txt").write_text("old")
    assert "exists; pass --overwrite" in _run_fail([str(room), "--out", str(out), *SMALL], capsys)
    # --overwrite replaces only a folder uq4r wrote (it holds the marker); this one is the user's
    assert ".uq4r-output marker" in _run_fail([str(room), "--out", str(out), "--overwrite", *SMALL], capsys)
    assert (out / "keep.txt").read_text() == "old"


def test_frame_slice_and_options():
    assert parse_frame_slice("2:10:3") == slice(2, 10, 3)
    assert parse_frame_slice("::2") == slice(None, None, 2)
    assert parse_frame_slice(None) == slice(None)
    for bad in ("5", "a:b", "1:2:0", "-1:"):
        with pytest.raises(ValueError, match="--frames"):
            parse_frame_slice(bad)
    with pytest.raises(KeyError, match="unknown predict option 'grid'"):
        PredictOptions.merged({"grid": 3})
    with pytest.raises(ValueError, match="window_overlap"):
        PredictOptions(window=4, window_overlap=4)


def test_read_input_frames_video_and_selection(tmp_path, room):
    from uq4r.predict.viz import write_video

    frames = [np.full((50, 60, 3), 20 * i, np.uint8) for i in range(6)]
    write_video(tmp_path / "v.mp4", frames, fps=5)
    x, idx, orig = read_input_frames(tmp_path / "v.mp4", max_side=504, frames=slice(1, 6, 2))
    assert idx.tolist() == [1, 3, 5] and orig == (50, 60) and tuple(x.shape) == (3, 3, 56, 56)
    assert x[0].mean() < x[2].mean()  # frames kept in order
    x, idx, orig = read_input_frames(room, max_side=112, frames=slice(6, None))
    assert idx.tolist() == [6, 7] and tuple(x.shape[-2:]) == (84, 112)
    with pytest.raises(ValueError, match="selects none"):
        read_input_frames(room, frames=slice(20, 30))


def test_flow_stride_follows_the_points_budget_and_full_density(tmp_path, room):
    o = PredictOptions()
    assert o.flow_stride is None and o.stride_for((350, 434)) == 4  # 88 x 109 = 9,592 <= 10,000 points
    for size, budget in (((350, 434), 1000), ((28, 42), 10_000), ((504, 504), 5000)):
        st = PredictOptions(flow_points=budget).stride_for(size)
        n = lambda s, size=size: -(-size[0] // s) * -(-size[1] // s)  # noqa: E731
        assert n(st) <= budget and (st == 1 or n(st - 1) > budget), (size, budget, st)
    assert PredictOptions(flow_stride=3).stride_for((350, 434)) == 3
    with pytest.raises(ValueError, match="flow_points"):
        PredictOptions(flow_points=0)
    with pytest.raises(ValueError, match="unknown precision"):
        PredictOptions(precision="fp16")
    p = Predictor("uq4r_tiny", device="cpu", track_grid=2, flow_points=54)
    plan = p.plan(3, (28, 42))
    assert (
        plan["flow_stride"] == 5 and plan["flow"] == 3 * 6 * 9 and plan["depth"] == 3 * 28 * 42 and plan["tracks"] == 12
    )
    frames, _, _ = read_input_frames(room, max_side=42, frames=slice(0, 3))
    assert p.predict(frames)["flow"].shape == (3, 6, 9, 3)
    est = p.estimate_seconds(frames)
    assert est["total"] == pytest.approx(sum(v for k, v in est.items() if k != "total")) and est["total"] > 0
    # --full-density is flow stride 1; it refuses a contradicting --flow-stride
    out = tmp_path / "full"
    assert (
        main(
            [
                str(room),
                "--out",
                str(out),
                *SMALL[: SMALL.index("--flow-stride")],
                *SMALL[SMALL.index("--flow-stride") + 2 :],
                "--full-density",
                "--precision",
                "fp32",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    meta = json.loads((out / "meta.json").read_text())
    assert meta["options"]["flow_stride"] == 1 and meta["precision"] == "fp32" and meta["threads"] == 1
    full = load_predictions(out)
    assert full["flow"].shape[1:3] == tuple(full["image_size"]) and int(full["flow_stride"]) == 1


def test_full_density_with_a_stride_is_refused(tmp_path, room, capsys):
    err = _run_fail([str(room), "--out", str(tmp_path / "x"), *SMALL, "--full-density"], capsys)
    assert "--full-density means --flow-stride 1" in err


def test_default_precision_and_threads(room):
    from uq4r.predict import free_cpu_threads
    from uq4r.runtime.precision import cpu_has_fast_bf16

    p = Predictor("uq4r_tiny", device="cpu")
    assert p.precision == ("bf16" if cpu_has_fast_bf16() else "fp32")
    n = free_cpu_threads(sample_s=0.05)
    import os

    assert 1 <= n <= len(os.sched_getaffinity(0))
    # bf16 products stay near fp32 (tolerances of tests/runtime/test_precision.py) and come back as float32
    frames, _, _ = read_input_frames(room, max_side=42, frames=slice(0, 3))
    a = Predictor(p.model, device="cpu", track_grid=2, flow_stride=3, precision="fp32").predict(frames)
    b = Predictor(p.model, device="cpu", track_grid=2, flow_stride=3, precision="bf16").predict(frames)
    for k in ("depth", "tracks_3d", "tracks_2d", "flow", "intrinsics"):
        assert b[k].dtype == np.float32, k
        with np.errstate(invalid="ignore"):  # a random model's focal length can be inf in both: equal, no difference
            d = np.where(a[k] == b[k], 0.0, np.abs(a[k] - b[k]))
        assert np.isfinite(d).all(), k
        assert np.median(d) <= 5e-3 * max(1.0, float(np.median(np.abs(a[k])))), (k, float(np.median(d)))


# -- cameras: view 0, finite intrinsics, a known camera (issues 28.5, 29.0) ------------------------
def _degenerate_fov_model():
    """A tiny model whose FoV activation is 0 in every view (relu of a large negative): K was inf before the clamp."""
    from uq4r.factory import create_model

    torch.manual_seed(0)
    model = create_model("uq4r_tiny").eval()
    with torch.no_grad():
        fc2 = model.camera_head.pose_branch.fc2
        fc2.weight[7:].zero_()
        fc2.bias[7:] = -10.0
        for p in model.camera_head.trunk.parameters():  # a head whose view 0 is far from the identity
            p.add_(0.2 * torch.randn_like(p))
    return model


def test_predict_view0_identity_and_finite_intrinsics(room):
    import math

    frames, _, _ = read_input_frames(room, max_side=42, frames=slice(0, 6))
    H, W = frames.shape[-2:]
    p = Predictor(_degenerate_fov_model(), device="cpu", track_grid=2, flow_stride=4, precision="fp32")
    with torch.no_grad():
        raw = p.model.camera_head(p.model.encode(frames[None]).camera_tokens)[-1]
    assert (raw[0, :, 7:] == 0).all() and raw[0, 0, :3].abs().max() > 1e-3  # the raw head: fov 0, view 0 moved
    pred = p.predict(frames)
    np.testing.assert_array_equal(pred["extrinsics_w2c"][0], np.eye(4, dtype=np.float32))
    K = pred["intrinsics"]
    assert np.isfinite(K).all()
    # the clamp's lower bound, 1 degree, written out: f = (side / 2) / tan(0.5 deg)
    np.testing.assert_allclose(K[:, 0, 0], (W / 2) / math.tan(math.radians(0.5)), rtol=1e-5)
    np.testing.assert_allclose(K[:, 1, 1], (H / 2) / math.tan(math.radians(0.5)), rtol=1e-5)
    # windows chained into view 0 of the clip: still the identity, still finite
    pw = Predictor(p.model, device="cpu", track_grid=2, flow_stride=4, precision="fp32", window=4, window_overlap=2)
    merged = pw.predict_video(frames)
    assert merged["windows"].tolist() == [[0, 4], [2, 6]]
    np.testing.assert_array_equal(merged["extrinsics_w2c"][0], np.eye(4, dtype=np.float32))
    assert np.isfinite(merged["intrinsics"]).all() and np.isfinite(merged["extrinsics_w2c"]).all()


def test_parse_and_scale_intrinsics(tmp_path):
    from uq4r.predict import parse_intrinsics, scale_intrinsics

    want = np.array([[500.0, 0, 320.0], [0, 510.0, 240.0], [0, 0, 1]])
    assert np.array_equal(parse_intrinsics("500,510,320,240"), want)
    (tmp_path / "k.txt").write_text("500 510 320 240\n")
    (tmp_path / "k3.txt").write_text("500 0 320\n0 510 240\n0 0 1\n")
    (tmp_path / "k.json").write_text('{"fx": 500, "fy": 510, "cx": 320, "cy": 240}')
    (tmp_path / "m.json").write_text("[[500, 0, 320], [0, 510, 240], [0, 0, 1]]")
    np.save(tmp_path / "k.npy", want)
    for name in ("k.txt", "k3.txt", "k.json", "m.json", "k.npy"):
        assert np.array_equal(parse_intrinsics(str(tmp_path / name)), want), name
    for bad, msg in (("1,2,3", "fx,fy,cx,cy"), ("0,510,320,240", "> 0"), ("a,b,c,d", "numbers")):
        with pytest.raises(ValueError, match=msg):
            parse_intrinsics(bad)
    np.save(tmp_path / "bad.npy", np.ones((3, 3)))
    with pytest.raises(ValueError, match="3x3 K must be"):
        parse_intrinsics(str(tmp_path / "bad.npy"))
    with pytest.raises(FileNotFoundError, match="nope.json"):
        parse_intrinsics(str(tmp_path / "nope.json"))
    # resizing 640x480 -> 56x42: a 3D point projects to the pixel whose *area* it fell in, in both images
    K2 = scale_intrinsics(want, (480, 640), (42, 56))
    X = np.array([0.3, -0.2, 2.0])
    u, v = (want @ X / X[2])[:2]
    u2, v2 = (K2 @ X / X[2])[:2]
    # pixel centres at integer coordinates: original x spans [x - 0.5, x + 0.5]; edges scale by 56 / 640
    assert u2 == pytest.approx((u + 0.5) * 56 / 640 - 0.5) and v2 == pytest.approx((v + 0.5) * 42 / 480 - 0.5)


def test_cli_known_intrinsics_used_for_every_output(tmp_path, room):
    from uq4r.io.export import world_points
    from uq4r.predict import parse_intrinsics, scale_intrinsics

    out = tmp_path / "k"
    assert main([str(room), "--out", str(out), *SMALL, "--intrinsics", "400,410,216.5,174.5"]) == 0
    pred = load_predictions(out)
    K = scale_intrinsics(parse_intrinsics("400,410,216.5,174.5"), (350, 434), tuple(pred["image_size"]))
    np.testing.assert_allclose(pred["intrinsics"], np.broadcast_to(K, pred["intrinsics"].shape), rtol=1e-6)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["intrinsics"] == "given" and meta["intrinsics_input"][0] == [400.0, 0.0, 216.5]
    # the clouds are the depth unprojected with the given K (the predicted one differs)
    free = tmp_path / "free"
    assert main([str(room), "--out", str(free), *SMALL]) == 0
    assert not np.allclose(load_predictions(free)["intrinsics"], pred["intrinsics"], rtol=0.1)
    pts = world_points(pred["depth"], pred["intrinsics"], pred["extrinsics_w2c"]).reshape(-1, 3)
    ply = read_ply(out / "points" / "static_fused.ply")["points"]
    if ply.shape[0]:
        d = np.abs(ply[:, None, :] - pts[None, :, :]).max(-1).min(-1)
        assert d.max() < 1e-5


def test_motion_prior_flag_makes_the_cameras_one_constant_rate_and_is_recorded(tmp_path, room):
    from uq4r.geometry.lie import se3_log

    # 4 frames: with 2, any path is a constant rate
    args = [*SMALL[:5], "0:4", *SMALL[6:]]
    out = tmp_path / "cv"
    assert main([str(room), "--out", str(out), *args, "--motion-prior", "constant_velocity"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["camera_motion_prior"] == "constant_velocity"
    E = torch.from_numpy(load_predictions(out)["extrinsics_w2c"]).double()  # (T, 4, 4), view 0 the identity
    q = geometry.matrix_to_quaternion_xyzw(E[:, :3, :3])
    omega, rho = se3_log(q, E[:, :3, 3])
    k = torch.arange(4, dtype=torch.float64)[:, None]
    assert torch.allclose(omega, k * omega[1], atol=1e-4) and torch.allclose(rho, k * rho[1], atol=1e-4)
    plain = tmp_path / "plain"
    assert main([str(room), "--out", str(plain), *args]) == 0  # uq4r_tiny has no prior: the checkpoint's own
    assert json.loads((plain / "meta.json").read_text())["camera_motion_prior"] is None
    E0 = torch.from_numpy(load_predictions(plain)["extrinsics_w2c"]).double()
    assert not torch.allclose(E0, E, atol=1e-4)


def test_motion_prior_on_a_head_without_the_option_is_refused(tmp_path, room, monkeypatch, capsys):
    from uq4r.predict import cli

    class NoPriorHead(torch.nn.Module):
        """A plugin camera head that knows nothing of motion priors."""

    class WithPluginHead(cli.Predictor):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.model.camera_head = NoPriorHead()

    monkeypatch.setattr(cli, "Predictor", WithPluginHead)
    out = tmp_path / "x"
    err = _run_fail([str(room), "--out", str(out), *SMALL, "--motion-prior", "none"], capsys)
    assert "--motion-prior" in err and "NoPriorHead" in err and "no motion_prior" in err
    assert not out.exists()


# -- every head's output in predictions.npz (issue 32.4) ------------------------------------------
def _register_motion_head():
    from torch import nn

    from uq4r.contracts import QueryHead
    from uq4r.registry import HEADS

    if "test_predict_motion_prob" in HEADS:
        return

    @HEADS.register("test_predict_motion_prob", test_config={"dim": 8})
    class MotionProbHead(QueryHead):
        """Toy plugin head: x (B, Q, dim) -> motion_prob (B, Q) in (0, 1), motion_logits (B, Q, 2)."""

        def __init__(self, dim: int) -> None:
            super().__init__()
            self.lin = nn.Linear(dim, 2)

        def provides(self):
            return {"motion_prob": ("B", "Q"), "motion_logits": ("B", "Q", 2)}

        def forward(self, x):
            z = self.lin(x)
            return {"motion_prob": torch.sigmoid(z[..., 0]), "motion_logits": z}


def test_plugin_head_and_dense_head_outputs_reach_predictions_npz(tmp_path, room):
    from uq4r.factory import create_model
    from uq4r.predict import write_outputs

    _register_motion_head()
    torch.manual_seed(0)
    model = create_model(
        "uq4r_tiny",
        **{"heads.motion": {"name": "test_predict_motion_prob"}, "dense_heads": {"depth": {"name": "dense_depth"}}},
    ).eval()
    frames, _, _ = read_input_frames(room, max_side=42, frames=slice(0, 3))
    T, H, W = 3, 28, 42
    p = Predictor(model, device="cpu", track_grid=2, flow_stride=3, precision="fp32")
    pred = p.predict(frames)
    assert pred["heads.motion_prob.tracks"].shape == (T, 4) and pred["heads.motion_logits.tracks"].shape == (T, 4, 2)
    assert pred["heads.motion_prob.flow"].shape == (T, 10, 14) and pred["dense.depth"].ndim == 3
    # the values are the head's own answers to the same queries
    with torch.no_grad():
        enc = model.encode(frames[None])
        uv = geometry.pixel_to_normalized(torch.as_tensor(pred["track_queries"]), H, W)[None]
        tr = model.query(enc, uv, 0, 2, heads=["motion"])
        fl = model.query_dense(enc, s=1, t=2, stride=3, heads=["motion"])
    np.testing.assert_allclose(pred["heads.motion_prob.tracks"][2], tr.raw["motion_prob"][0].numpy(), atol=1e-5)
    np.testing.assert_allclose(pred["heads.motion_prob.flow"][1], fl.raw["motion_prob"][0].numpy(), atol=1e-5)
    np.testing.assert_allclose(pred["dense.depth"], enc.dense["depth"][0].numpy(), rtol=1e-5)
    # written into predictions.npz, single window and windowed alike
    out = tmp_path / "o"
    out.mkdir()
    summary = write_outputs(p.predict_video(frames), out, p.options)
    with np.load(out / "predictions.npz", allow_pickle=False) as z:
        for k in ("heads.motion_prob.tracks", "heads.motion_logits.flow", "dense.depth"):
            np.testing.assert_array_equal(z[k], pred[k])
    assert "heads.motion_prob.flow" in summary["extra_outputs"]
    pw = Predictor(model, device="cpu", track_grid=2, flow_stride=3, precision="fp32", window=2, window_overlap=1)
    merged = pw.predict_video(frames)
    assert merged["heads.motion_prob.tracks"].shape == (T, 4) and merged["heads.motion_prob.flow"].shape == (T, 10, 14)
    # frame 0..1 from window 0, frame 2 from window 1 (re-seeded tracks), flow of pair (1, 2) from window 1
    w0 = pw.predict(frames[:2])
    np.testing.assert_allclose(merged["heads.motion_prob.tracks"][:2], w0["heads.motion_prob.tracks"], atol=1e-6)
    np.testing.assert_allclose(merged["dense.depth"][:2], w0["dense.depth"], atol=1e-6)


# -- depth on a stride, progress -------------------------------------------------------------------
def test_depth_stride_decodes_a_grid_and_interpolates(room):
    frames, _, _ = read_input_frames(room, max_side=42, frames=slice(0, 2))
    H, W = frames.shape[-2:]
    full = Predictor("uq4r_tiny", device="cpu", track_grid=2, flow_stride=3, precision="fp32", depth_stride=1)
    coarse = Predictor(full.model, device="cpu", track_grid=2, flow_stride=3, precision="fp32", depth_stride=4)
    a, b = full.predict(frames)["depth"], coarse.predict(frames)["depth"]
    assert b.shape == a.shape == (2, H, W)
    np.testing.assert_allclose(b[:, ::4, ::4], a[:, ::4, ::4], rtol=1e-4)  # grid points: the same queries
    # pixel (y=2, x=5): between grid rows 0, 4 and columns 4, 8 -> bilinear of those four
    g = a[:, ::4, ::4]
    want = (g[:, 0, 1] * 0.75 + g[:, 0, 2] * 0.25) * 0.5 + (g[:, 1, 1] * 0.75 + g[:, 1, 2] * 0.25) * 0.5
    np.testing.assert_allclose(b[:, 2, 5], want, rtol=1e-4)
    o = PredictOptions()
    assert o.depth_stride_for((378, 504)) == 2 and o.depth_stride_for((196, 252)) == 1  # 50,000 points per frame
    assert coarse.plan(2, (H, W))["depth"] == 2 * 7 * 11


def test_progress_line_counts_frames_and_gives_an_eta(monkeypatch):
    import uq4r.predict.cli as mod

    clock = [100.0]
    monkeypatch.setattr(mod.time, "perf_counter", lambda: clock[0])
    est = {"encode": 1.0, "depth": 5.0, "tracks": 1.0, "flow": 3.0, "total": 10.0}
    pr = mod.Progress(795, 33, est, enabled=False)
    assert "0/795 frames" in pr.line() and "ETA 10s" in pr.line()  # nothing measured yet: the estimate
    clock[0] = 160.0
    pr.update("window 2/33 depth", 5, 10)  # 1 window + encode (0.1) + half the depth (0.25) of 33 windows
    f = (1 + 0.1 + 0.25) / 33
    assert pr.fraction == pytest.approx(f)
    assert pr.eta() == pytest.approx(60.0 * (1 - f) / f)
    pr.frames(31)
    line = pr.line()
    assert line.startswith("uq4r predict: 31/795 frames, window 2/33 depth 5/10, 1m00s elapsed, ETA ") and "h" in line
