"""PointOdyssey reader against files written the way the official code writes them.

The fixture follows y-zheng18/point_odyssey ``utils/gen_tracking_indoor.py`` field by field:
RGB through ``cv2.imwrite`` as ``rgbs/rgb_%05d.jpg`` (lines 162-164); depth clipped to
[0, 1000] m, ``* 65535 / 1000`` and ``astype(np.uint16)`` (lines 166-175); annotations with
``np.savez`` (line 215) from world points projected as ``K (RT X) / Z`` (``reprojection``,
lines 36-42; world points are built by ``utils/reprojection.py`` ``inverse_projection``,
lines 35-51). The v1.2 key names and ``info.npz`` (the annotations' shape) are those aharley/pips2
``datasets/pointodysseydataset_3d.py`` reads (lines 75-81 and 113-119); the validity rules
checked below are pips2's (the 100 m filter, lines 121-127; non-finite ``trajs_2d``, lines
148-162). Expected numbers are computed here from those formulas, not by the reader.
"""

from __future__ import annotations

import tracemalloc
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from pickle_payloads import creates

from uq4r.data import format_writers as ex
from uq4r.data.pointodyssey import PointOdysseyDataset, read_depth_png_u16, read_npz_headers, read_npz_rows
from uq4r.data.sample import validate_sample

T, N, H, W = 4, 6, 24, 32
K = np.array([[30.0, 0.0, 15.5], [0.0, 28.0, 11.5], [0.0, 0.0, 1.0]])
# pixel centres (x, y) and z-depth of each point at frame 0; the camera then moves along +x
PIX0 = np.array([[4, 6], [10, 12], [20, 8], [28, 20], [15, 15], [7, 19]], dtype=np.float64)
Z0 = np.array([3.0, 4.5, 5.0, 6.0, 7.25, 8.0])
NEAR_Z = 12.3456  # depth of the non-sky rows; sky rows (y < 3) are 5 km away


def _rt(t: int) -> np.ndarray:
    """World-to-camera of frame t: camera centre at x = 0.1 t."""
    RT = np.eye(4)
    RT[0, 3] = -0.1 * t
    return RT


def _inverse_projection(pix: np.ndarray, z: np.ndarray, RT: np.ndarray) -> np.ndarray:
    """point_odyssey utils/reprojection.py inverse_projection: K^-1 [u, v, 1] z, then RT^-1."""
    cam = (np.linalg.inv(K) @ np.concatenate([pix, np.ones((len(pix), 1))], 1).T * z).T
    return (np.linalg.inv(RT) @ np.concatenate([cam, np.ones((len(cam), 1))], 1).T).T[:, :3]


def _reprojection(points: np.ndarray, RT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """point_odyssey utils/gen_tracking_indoor.py reprojection: uv = K (RT X / Z), and Z."""
    xyz = (RT @ np.concatenate([points, np.ones((len(points), 1))], 1).T).T[:, :3]
    z = xyz[:, 2:]
    return (K @ (xyz / z).T).T[:, :2], z[:, 0]


def _official_depth_u16(depth_m: np.ndarray) -> np.ndarray:
    """gen_tracking_indoor.py lines 168-174: clip to [0, 1000], scale to 65535, floor to uint16."""
    data = depth_m.copy()
    data[data > 1000] = 1000
    data[data < 0] = 0
    return (data * 65535 / 1000).astype(np.uint16)


def write_official_sequence(seq: Path, compressed: bool = False, with_info: bool = True) -> dict[str, np.ndarray]:
    """One sequence in the released layout; returns the arrays written."""
    (seq / "rgbs").mkdir(parents=True)
    (seq / "depths").mkdir()
    world = _inverse_projection(PIX0, Z0, _rt(0))
    trajs_3d = np.repeat(world[None], T, 0)
    trajs_3d[3:, 2] += [200.0, 0, 0]  # point 2 jumps 200 m at frame 3: pips2's "huge" filter
    trajs_3d[2, 4] = np.nan  # point 4: NaN world position at frame 2
    trajs_2d, visibs = np.zeros((T, N, 2)), np.ones((T, N), dtype=bool)
    for t in range(T):
        trajs_2d[t], _ = _reprojection(trajs_3d[t], _rt(t))
    trajs_2d[1, 1] = np.nan  # point 1: NaN pixel at frame 1 (as in released sequences)
    visibs[2, 0] = False  # point 0 occluded at frame 2
    for t in range(T):
        rng = np.random.default_rng(t)
        cv2.imwrite(str(seq / "rgbs" / f"rgb_{t:05d}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        depth = np.full((H, W), NEAR_Z)
        depth[:3] = 5000.0  # sky: beyond the writer's 1000 m clip
        cv2.imwrite(str(seq / "depths" / f"depth_{t:05d}.png"), _official_depth_u16(depth))
    arrays = {
        "trajs_2d": trajs_2d.astype(np.float32),
        "trajs_3d": trajs_3d.astype(np.float32),
        "valids": np.ones((T, N), dtype=bool),
        "visibs": visibs,
        "intrinsics": np.repeat(K[None], T, 0).astype(np.float32),
        "extrinsics": np.stack([_rt(t) for t in range(T)]).astype(np.float32),
    }
    (np.savez_compressed if compressed else np.savez)(seq / "anno.npz", **arrays)
    if with_info:
        np.savez(seq / "info.npz", trajs_3d=np.array(arrays["trajs_3d"].shape))
    return arrays


@pytest.fixture
def official(tmp_path):
    arrays = write_official_sequence(tmp_path / "PointOdyssey" / "train" / "seq_a")
    return tmp_path / "PointOdyssey", arrays


def test_official_layout_reads_right(official):
    root, arrays = official
    ds = PointOdysseyDataset(str(root), num_views=3, num_queries=32, max_side=None, multiple=1)
    r = ds.load_frames(0, torch.arange(T))
    # sky (written 65535 by the 1000 m clip) is invalid, not 1000 m; elsewhere floor(z * 65.535) / 65.535
    assert not r.depth_valid[:, :3].any() and (r.depth[:, :3] == 0).all()
    expect = np.floor(NEAR_Z * 65535 / 1000) * 1000 / 65535
    assert r.depth_valid[:, 3:].all() and torch.allclose(r.depth[:, 3:], torch.tensor(expect, dtype=torch.float32))
    assert torch.equal(r.intrinsics, torch.from_numpy(arrays["intrinsics"]))
    assert torch.equal(r.extrinsics, torch.from_numpy(arrays["extrinsics"]))
    # K [E X] of the frame-0 world points lands on the pixels they were built from (world-to-camera, centres)
    cam = (r.extrinsics[0] @ torch.cat([r.tracks_3d[0], torch.ones(N, 1)], 1).T).T[:, :3]
    uv = (r.intrinsics[0] @ (cam / cam[:, 2:]).T).T[:, :2]
    assert torch.allclose(uv, torch.from_numpy(PIX0).float(), atol=1e-4)
    assert torch.allclose(cam[:, 2], torch.from_numpy(Z0).float(), atol=1e-5)
    valid, vis = r.track_valid, r.track_visible
    assert not valid[:, 2].any()  # moved 200 m: sum_t |X_t - X_0| >= 100 m
    assert not valid[:, 4].any()  # a NaN world position fails the same test (NaN < 100 is False)
    assert not valid[1, 1] and not vis[1, 1] and valid[[0, 2, 3], 1].all()  # NaN pixel: that frame only
    assert torch.equal(r.tracks_2d[1, 1], torch.zeros(2))
    assert valid[2, 0] and not vis[2, 0] and vis[[0, 1, 3], 0].all()  # occluded, still valid
    assert valid[:, [3, 5]].all() and vis[:, [3, 5]].all()
    s = ds[0]
    validate_sample(s)
    assert s["query_valid"].any()


def test_huge_motion_filter_can_be_turned_off(official):
    root, _ = official
    ds = PointOdysseyDataset(str(root), max_track_motion_m=None)
    r = ds.load_frames(0, torch.arange(T))
    assert r.track_valid[:, 2].all()  # kept: only pips2's filter dropped it
    assert r.track_valid[:, 4].sum() == T - 1 and not r.track_valid[2, 4]  # NaN 3-D: that frame only


def test_compressed_annotations_read_the_same_rows(tmp_path):
    a = write_official_sequence(tmp_path / "train" / "seq_z", compressed=True)
    members = read_npz_headers(tmp_path / "train" / "seq_z" / "anno.npz")
    assert all(m.data_offset is None for m in members.values())  # deflated: streamed, not memory-mapped
    rows = np.array([3, 0, 3])
    for k, m in members.items():
        assert np.array_equal(read_npz_rows(tmp_path / "train" / "seq_z" / "anno.npz", m, rows), a[k][rows], True)
    write_official_sequence(tmp_path / "train" / "seq_s")
    stored = read_npz_headers(tmp_path / "train" / "seq_s" / "anno.npz")
    assert all(m.data_offset is not None for m in stored.values())  # np.savez: stored, memory-mapped
    assert np.array_equal(read_npz_rows(tmp_path / "train" / "seq_s" / "anno.npz", stored["trajs_2d"], rows),
                          a["trajs_2d"][rows], True)  # fmt: skip
    ds = PointOdysseyDataset(str(tmp_path))
    r0, r1 = (ds.load_frames(i, torch.tensor([0, 2])) for i in (0, 1))
    assert torch.equal(r0.tracks_2d, r1.tracks_2d) and torch.equal(r0.track_visible, r1.track_visible)


def test_build_reads_headers_only_and_a_sample_reads_its_frames_only(tmp_path):
    seq = tmp_path / "train" / "big"
    Tb, Nb = 40, 20_000
    (seq / "rgbs").mkdir(parents=True)
    for t in range(Tb):
        cv2.imwrite(str(seq / "rgbs" / f"rgb_{t:05d}.jpg"), np.zeros((8, 8, 3), np.uint8))
    np.savez(
        seq / "anno.npz",
        trajs_2d=np.zeros((Tb, Nb, 2), np.float32),
        trajs_3d=np.zeros((Tb, Nb, 3), np.float32),
        valids=np.ones((Tb, Nb), bool),
        visibs=np.ones((Tb, Nb), bool),
        intrinsics=np.repeat(K[None], Tb, 0),
        extrinsics=np.repeat(np.eye(4)[None], Tb, 0),
    )
    total = Tb * Nb * (8 + 12 + 2)  # 17.6 MB of annotations
    tracemalloc.start()
    ds = PointOdysseyDataset(str(tmp_path), num_views=2, max_side=None)
    build_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.reset_peak()
    r = ds.load_frames(0, torch.tensor([1, 35]))
    load_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert r.tracks_3d.shape == (2, Nb, 3)
    assert build_peak < 1_000_000, build_peak  # headers only (no info.npz here)
    assert load_peak < 0.25 * total, (load_peak, total)  # 2 of 40 frames (and their float32 / bool copies)


def test_layout_violations_fail_with_one_line_errors(tmp_path):
    seq = tmp_path / "train" / "seq_a"
    a = write_official_sequence(seq)
    anno = seq / "anno.npz"
    np.savez(anno, **{k: v for k, v in a.items() if k != "visibs"})
    with pytest.raises(KeyError, match=r"anno.npz: missing key\(s\) \['visibs'\]") as e:
        PointOdysseyDataset(str(tmp_path), strict=True)
    assert str(seq) in str(e.value) and "\n" not in str(e.value)
    with pytest.warns(UserWarning, match="skipping"), pytest.raises(ValueError, match="no readable"):
        PointOdysseyDataset(str(tmp_path))
    np.savez(anno, **{**a, "valids": a["valids"][:, :3]})
    with pytest.raises(ValueError, match=r"anno.npz: 'valids' must have shape \(4, 6\)") as e:
        PointOdysseyDataset(str(tmp_path), strict=True)
    assert str(anno) in str(e.value) and "\n" not in str(e.value)
    np.savez(anno, **a)
    np.savez(seq / "info.npz", trajs_3d=np.array([T, N + 1, 3]))
    with pytest.raises(ValueError, match=r"info.npz: 'trajs_3d' says shape \(4, 7, 3\)"):
        PointOdysseyDataset(str(tmp_path), strict=True)
    (seq / "info.npz").unlink()
    (seq / "rgbs" / "rgb_00003.jpg").unlink()
    with pytest.raises(ValueError, match="3 images rgbs/rgb_"):
        PointOdysseyDataset(str(tmp_path), strict=True)
    with pytest.raises(FileNotFoundError, match=r"looked for .*nowhere/val/<seq>/anno.npz"):
        PointOdysseyDataset(str(tmp_path / "nowhere"), split="val")


def test_object_arrays_are_refused_without_running_their_pickle(tmp_path):
    seq = tmp_path / "train" / "seq_a"
    a = write_official_sequence(seq)
    marker = tmp_path / "pwned"

    np.savez(seq / "anno.npz", **{**a, "visibs": np.array([creates(marker)], dtype=object)})
    with pytest.raises(ValueError, match=r"'visibs' holds Python objects \(needs pickle\), refused"):
        PointOdysseyDataset(str(tmp_path), strict=True)
    assert not marker.exists()
    np.savez(seq / "anno.npz", **a)
    np.savez(seq / "info.npz", trajs_3d=np.array([creates(marker)], dtype=object))
    with pytest.raises(ValueError, match=r"info.npz: not a readable info.npz"):
        PointOdysseyDataset(str(tmp_path), strict=True)
    assert not marker.exists()


def test_root_may_be_the_dataset_the_split_or_one_sequence(official):
    root, _ = official
    for r in (root, root / "train", root / "train" / "seq_a"):
        ds = PointOdysseyDataset(str(r))
        assert len(ds.sequences) == 1 and ds.sequence_length(0) == T
    write_official_sequence(root / "val" / "seq_v")
    assert PointOdysseyDataset(str(root), split="val").sequences[0].path.name == "seq_v"


def test_depth_png_sentinel(tmp_path):
    path = tmp_path / "depth_00000.png"
    cv2.imwrite(str(path), np.array([[0, 1, 65534, 65535]], dtype=np.uint16))
    d, v = read_depth_png_u16(path)
    assert v.tolist() == [[False, True, True, False]]
    assert torch.allclose(d, torch.tensor([[0.0, 1000 / 65535, 65534 * 1000 / 65535, 0.0]]))


# ----------------------------------------------------------------------------- exporter round trip
@pytest.fixture(scope="module")
def clip():
    return ex.synthetic_raw_clip(seed=4, num_views=3, height=20, width=28, num_tracks=40)


def test_exporter_writes_the_official_layout(clip, tmp_path):
    seq = ex.export_pointodyssey(clip, tmp_path)
    assert seq == tmp_path / "train" / clip.name and (seq / "info.npz").is_file()
    assert (seq / "rgbs" / "rgb_00000.jpg").is_file()
    r = PointOdysseyDataset(str(tmp_path)).load_frames(0, torch.arange(3))
    assert (r.images - clip.images).abs().mean() < 0.06  # JPEG, as released
    step = 1000 / 65535
    assert ((clip.depth - r.depth) >= -1e-4).all() and ((clip.depth - r.depth) <= step + 1e-4).all()  # floored
    assert torch.allclose(r.intrinsics, clip.intrinsics) and torch.allclose(r.extrinsics, clip.extrinsics)
    m = clip.track_valid
    assert torch.allclose(r.tracks_3d[m], clip.tracks_3d[m]) and torch.equal(r.track_visible, clip.track_visible & m)


def test_track_samples_match_generator_ground_truth(clip, tmp_path):
    ex.export_pointodyssey(clip, tmp_path)
    ds = PointOdysseyDataset(
        str(tmp_path), num_views=3, num_queries=200, max_side=None, multiple=1, normalize=False, max_stride=1
    )
    s = ds[0]
    validate_sample(s)
    m = s["query_valid"]
    # queries are annotated tracks: their target points are some track's positions
    pts = clip.tracks_3d.reshape(-1, 3)
    d = torch.cdist(s["target_point"][m], pts, compute_mode="donot_use_mm_for_euclid_dist").min(-1).values
    assert m.sum() > 100 and d.max() < 1e-4
    assert torch.equal(s["dynamic"], (s["flow"].norm(dim=-1) > 0.02) & m)


def test_broken_clip_is_skipped_mid_epoch(tmp_path):
    for seed in (1, 2):
        c = ex.synthetic_raw_clip(seed=seed, num_views=3, height=14, width=14, num_tracks=16)
        ex.export_pointodyssey(c, tmp_path)
    ds = PointOdysseyDataset(str(tmp_path), num_views=3, num_queries=16, max_side=None)
    (ds.sequences[0].path / "rgbs" / "rgb_00001.jpg").write_bytes(b"not an image")  # a flaky disk
    with pytest.warns(UserWarning, match="skipping sample 0"):
        s = ds[0]
    validate_sample(s)
    assert s["images"].shape[-1] == 14
    (ds.sequences[1].path / "anno.npz").write_bytes(b"PK\x03\x04 truncated")  # a torn download
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        ds2 = PointOdysseyDataset(str(tmp_path), num_views=3, num_queries=16, max_side=None)
    assert len(ds2.sequences) == 1 and any("not a readable .npz" in str(x.message) for x in w)
