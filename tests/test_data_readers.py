"""Readers: files written from the generator read back equal; malformed files fail clearly or are skipped."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
import torch

from uq4r.data import exporters as ex
from uq4r.data.dynamic_replica import DynamicReplicaDataset, pytorch3d_to_opencv
from uq4r.data.folder import FolderDataset
from uq4r.data.kubric import KubricDataset
from uq4r.data.pointodyssey import PointOdysseyDataset
from uq4r.data.sample import validate_sample
from uq4r.data.sintel import SintelDataset, read_dpt
from uq4r.data.tapvid3d import TapVid3DDataset
from uq4r.registry import DATASETS

U8 = 1.0 / 255 + 1e-6  # PNG rounding of [0,1] colours


@pytest.fixture(scope="module")
def clip():
    return ex.synthetic_raw_clip(seed=4, num_views=3, height=20, width=28, num_tracks=40)


def _same_cameras(a, b, atol=1e-4):
    assert torch.allclose(a.intrinsics, b.intrinsics, atol=atol)
    assert torch.allclose(a.extrinsics, b.extrinsics, atol=atol)


def _same_tracks(a, b, atol=1e-4):
    m = a.track_valid
    assert torch.equal(b.track_valid[m], m[m])
    assert torch.allclose(a.tracks_3d[m], b.tracks_3d[m], atol=atol)
    assert torch.equal(a.track_visible, b.track_visible & a.track_valid)


def _read_all(ds):
    return ds.load_frames(0, torch.arange(ds.sequence_length(0)))


def test_pointodyssey_round_trip(clip, tmp_path):
    ex.export_pointodyssey(clip, tmp_path)
    r = _read_all(PointOdysseyDataset(str(tmp_path)))
    assert (r.images - clip.images).abs().max() <= U8
    assert (r.depth - clip.depth).abs().max() <= 1000 / 65535  # uint16 quantization
    _same_cameras(clip, r)
    _same_tracks(clip, r)
    assert torch.allclose(r.tracks_2d, clip.tracks_2d)


def test_tapvid3d_round_trip_camera_frame_tracks(clip, tmp_path):
    ex.export_tapvid3d(clip, tmp_path)
    r = _read_all(TapVid3DDataset(str(tmp_path)))
    assert (r.images - clip.images).abs().mean() < 0.06  # JPEG (4:2:0 chroma) on busy textures
    assert torch.allclose(r.depth, clip.depth)
    _same_cameras(clip, r)
    _same_tracks(clip, r)


def test_kubric_round_trip_and_depth_lifting(clip, tmp_path):
    seq = ex.export_kubric(clip, tmp_path)
    r = _read_all(KubricDataset(str(tmp_path)))
    assert (r.images - clip.images).abs().max() <= U8
    _same_cameras(clip, r)
    _same_tracks(clip, r)
    ann = np.load(seq / f"{seq.name}.npy", allow_pickle=True).item()
    del ann["tracks_3d"]  # 2-D-only export: 3-D lifted from depth where visible
    np.save(seq / f"{seq.name}.npy", ann, allow_pickle=True)
    lifted = _read_all(KubricDataset(str(tmp_path)))
    m = lifted.track_valid
    assert m.sum() > 20 and (lifted.tracks_3d[m] - clip.tracks_3d[m]).norm(dim=-1).median() < 0.05


def test_dynamic_replica_round_trip(clip, tmp_path):
    ex.export_dynamic_replica(clip, tmp_path)
    r = _read_all(DynamicReplicaDataset(str(tmp_path)))
    assert (r.images - clip.images).abs().max() <= U8
    assert torch.allclose(r.depth, clip.depth, rtol=1e-3)  # float16
    _same_cameras(clip, r)
    assert torch.allclose(r.tracks_3d, clip.tracks_3d, atol=1e-5)
    assert torch.equal(r.track_visible, clip.track_visible & clip.track_valid)


def test_pytorch3d_camera_conversion_known_values():
    # identity PyTorch3D camera = OpenCV camera rotated 180 deg about z; pp 0 = image centre
    E, K = pytorch3d_to_opencv(
        {
            "R": np.eye(3).tolist(),
            "T": [1.0, 2.0, 3.0],
            "focal_length": [2.0, 2.0],
            "principal_point": [0.0, 0.0],
            "intrinsics_format": "ndc_isotropic",
        },
        100,
        200,
    )
    assert torch.allclose(E[:3, :3], torch.diag(torch.tensor([-1.0, -1.0, 1.0])))
    assert torch.allclose(E[:3, 3], torch.tensor([-1.0, -2.0, 3.0]))
    assert torch.allclose(K, torch.tensor([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]]))


def test_sintel_round_trip(clip, tmp_path):
    ex.export_sintel(clip, tmp_path)
    ds = SintelDataset(str(tmp_path))
    r = _read_all(ds)
    assert (r.images - clip.images).abs().max() <= U8
    assert torch.equal(r.depth, clip.depth)
    _same_cameras(clip, r)
    s = ds[0]
    validate_sample(s)
    assert torch.equal(s["query_s"], s["query_t"])  # no flow in Sintel: self-pairs only


def test_folder_round_trip(clip, tmp_path):
    ex.export_folder(clip, tmp_path)
    r = _read_all(FolderDataset(str(tmp_path)))
    assert (r.images - clip.images).abs().max() <= U8
    assert torch.allclose(r.depth, clip.depth)
    _same_cameras(clip, r)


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


@pytest.mark.parametrize("name", ["pointodyssey", "tapvid3d", "kubric", "dynamic_replica", "sintel", "folder"])
def test_registered_readers_build_from_test_config(name):
    s = DATASETS.build(DATASETS.test_config(name))[0]
    validate_sample(s)
    assert s["dataset"] == name and s["images"].shape[0] == 3


def test_pointodyssey_missing_key_and_nan_tracks(clip, tmp_path):
    seq = ex.export_pointodyssey(clip, tmp_path)
    a = dict(np.load(seq / "anno.npz"))
    t3 = a["trajs_3d"].copy()
    t3[:, :5] = np.nan  # as in some released sequences
    np.savez(seq / "anno.npz", **{**a, "trajs_3d": t3})
    with pytest.warns(UserWarning, match="NaN"):
        ds = PointOdysseyDataset(str(tmp_path), num_views=3, num_queries=64, max_side=None)
    s = ds[0]
    validate_sample(s)
    assert torch.isfinite(s["target_point"]).all()
    del a["visibs"]
    np.savez(seq / "anno.npz", **a)
    with pytest.raises(KeyError, match="visibs"):
        PointOdysseyDataset(str(tmp_path), strict=True)
    with pytest.warns(UserWarning, match="skipping"), pytest.raises(ValueError, match="no readable"):
        PointOdysseyDataset(str(tmp_path))


def test_malformed_files_give_clear_errors(clip, tmp_path):
    p = ex.export_tapvid3d(clip, tmp_path / "tv")
    a = dict(np.load(p, allow_pickle=True))
    np.savez(p, **{**a, "visibility": a["visibility"][:, :3]})
    ds = TapVid3DDataset(str(tmp_path / "tv"))
    with pytest.raises(ValueError, match="visibility"):
        ds.load_frames(0, torch.arange(2))
    ex.export_sintel(clip, tmp_path / "si")
    dpt = next((tmp_path / "si").rglob("*.dpt"))
    dpt.write_bytes(dpt.read_bytes()[:-8])
    with pytest.raises(ValueError, match="does not match"):
        read_dpt(dpt)
    ex.export_dynamic_replica(clip, tmp_path / "dr")
    with gzip.open(tmp_path / "dr" / "frame_annotations_train.jgz", "rt") as f:
        recs = json.load(f)
    del recs[0]["viewpoint"]["R"]
    with gzip.open(tmp_path / "dr" / "frame_annotations_train.jgz", "wt") as f:
        json.dump(recs, f)
    with pytest.raises(ValueError, match="'R'"):
        DynamicReplicaDataset(str(tmp_path / "dr"), strict=True)


def test_broken_clip_is_skipped_mid_epoch(clip, tmp_path):
    for seed in (1, 2):
        c = ex.synthetic_raw_clip(seed=seed, num_views=3, height=14, width=14, num_tracks=16)
        ex.export_pointodyssey(c, tmp_path)
    ds = PointOdysseyDataset(str(tmp_path), num_views=3, num_queries=16, max_side=None)
    bad = ds.sequences[0][1][1]
    bad.write_bytes(b"not an image")  # corrupted after indexing, as on a flaky disk
    with pytest.warns(UserWarning, match="skipping sample 0"):
        s = ds[0]
    validate_sample(s)
    assert s["images"].shape[-1] == 14


# ----------------------------------------------------------------------------- shared scan loop
def test_scan_sequences_skips_with_a_warning_or_raises_when_strict():
    from uq4r.data.formats import scan_sequences

    def read(x):
        if x == "bad":
            raise ValueError("broken header")
        return None if x == "not_a_sequence" else x.upper()

    with pytest.warns(UserWarning, match="myreader: skipping bad: broken header"):
        got = scan_sequences("myreader", ["a", "bad", "not_a_sequence", "b"], read, strict=False, empty="none")
    assert got == ["A", "B"]  # order kept; a non-sequence is dropped silently
    with pytest.raises(ValueError, match="broken header"):
        scan_sequences("myreader", ["a", "bad"], read, strict=True, empty="none")
    with pytest.warns(UserWarning), pytest.raises(ValueError, match="nothing readable"):
        scan_sequences("myreader", ["bad"], read, strict=False, empty="nothing readable")
    with pytest.raises(TypeError):  # only the listed error types mean "a broken sequence"
        scan_sequences("myreader", [1], lambda x: x + "s", strict=False, empty="none")


def test_readers_take_format_constants_from_formats_not_the_fixture_writer():
    from uq4r.data import formats

    assert ex.SINTEL_TAG == formats.SINTEL_TAG and ex.resolve_root is formats.resolve_root
    with pytest.raises(KeyError, match="no synthetic writer for format 'nope'"):
        formats.resolve_root("synthetic", "nope")
    assert formats.resolve_root("/some/where", "nope").as_posix() == "/some/where"
