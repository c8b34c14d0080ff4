"""Readers: files written from the generator read back equal; malformed files fail clearly or are skipped.

PointOdyssey and Dynamic Replica: tests/data/test_data_pointodyssey.py, tests/data/test_data_dynamic_replica.py;
Kubric and TAPVid-3D: tests/data/test_data_kubric.py, tests/data/test_data_tapvid3d.py.
"""

from __future__ import annotations

import pytest
import torch

from uq4r.data import format_writers as ex
from uq4r.data.folder import FolderDataset
from uq4r.data.sample import validate_sample
from uq4r.data.sintel import SintelDataset, read_dpt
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


@pytest.mark.parametrize("name", ["pointodyssey", "tapvid3d", "kubric", "dynamic_replica", "sintel", "folder"])
def test_registered_readers_build_from_test_config(name):
    s = DATASETS.build(DATASETS.test_config(name))[0]
    validate_sample(s)
    assert s["dataset"] == name and s["images"].shape[0] == 3


def test_malformed_files_give_clear_errors(clip, tmp_path):
    ex.export_sintel(clip, tmp_path / "si")
    dpt = next((tmp_path / "si").rglob("*.dpt"))
    dpt.write_bytes(dpt.read_bytes()[:-8])
    with pytest.raises(ValueError, match="does not match"):
        read_dpt(dpt)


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

    with pytest.raises(KeyError, match="no synthetic writer for format 'nope'"):
        formats.resolve_root("synthetic", "nope")
    assert formats.resolve_root("/some/where", "nope").as_posix() == "/some/where"
