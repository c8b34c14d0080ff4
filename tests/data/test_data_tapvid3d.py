"""TAPVid-3D / WorldTrack reader against files written the way the official code writes them; no pickles.

Fixture writers follow, field by field:

* google-deepmind/tapnet ``tapnet/tapvid3d/annotation_generation/adt_utils.py`` (@ c2cbab8) line 164
  (``rgb_jpegs = [np.array(tf.io.encode_jpeg(im)).item() for im in rgb_ims]``: a list of JPEG byte strings;
  here encoded with OpenCV, TensorFlow is not installed) and lines 179-188 (the ``example`` dict:
  ``images_jpeg_bytes``, ``queries_xyt``, ``tracks_XYZ``, ``visibility``, ``fx_fy_cx_cy`` =
  ``[FOCAL_LENGTH, FOCAL_LENGTH, WIDTH / 2, HEIGHT / 2]``, then ``np.savez(track_fn, **example)``), with the
  README's ``extrinsics_w2c`` (T,4,4) of the moving-camera subsets; the colab
  ``colab/load_and_visualize_tapvid3d_samples.ipynb`` reads the file with a plain ``np.load`` (no pickle);
* zhaoliangzhang/St4RTrack ``data/construct_po_bench.py`` (@ c0adf08), the WorldTrack ``po_mini`` files:
  ``np.savez_compressed(images_jpeg_bytes=<list of bytes>, tracks_XYZ=<list of (N,3)>, fx_fy_cx_cy=<list>,
  visibility=..., depth_map=<list of (H,W)>, extrinsics_w2c=...)``, no ``queries_xyt``.

Expected numbers come from the world points the fixtures are built from.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import torch
from pickle_payloads import creates

from uq4r.data import format_writers as ex
from uq4r.data.sample import validate_sample
from uq4r.data.tapvid3d import TapVid3DDataset, read_tapvid3d

H, W, F = 20, 28, 30.0


def _scene(T=3, N=12, seed=0):
    """World points (T,N,3), world-to-camera extrinsics (T,4,4) of a camera sliding along x, visibility (T,N)."""
    rng = np.random.default_rng(seed)
    world = rng.uniform([-1, -1, 4], [1, 1, 8], (N, 3))[None] + np.linspace(0, 0.2, T)[:, None, None]
    E = np.tile(np.eye(4), (T, 1, 1))
    c, s = np.cos(0.1), np.sin(0.1)
    for t in range(T):
        E[t, :3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) if t % 2 else np.eye(3)
        E[t, :3, 3] = [-0.3 * t, 0.05 * t, 0.0]
    cam = np.einsum("tij,tnj->tni", E[:, :3, :3], world) + E[:, None, :3, 3]
    vis = rng.random((T, N)) > 0.25
    return world, E, cam, vis


def _jpegs(T, seed=0):
    """A list of JPEG byte strings and the decoded frames (what a reader must get back)."""
    rng = np.random.default_rng(seed)
    out, decoded = [], []
    for _ in range(T):
        bgr = cv2.resize(rng.integers(0, 255, (5, 7, 3), dtype=np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
        buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        out.append(buf)
        decoded.append(cv2.cvtColor(cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
    return out, np.stack(decoded)


def _write_adt_style(path, cam, vis, E=None, extra=None):
    """adt_utils.py lines 164, 179-188: the example dict saved with np.savez."""
    jpegs, decoded = _jpegs(len(cam))
    first = np.argmax(vis, axis=0)
    n = np.arange(cam.shape[1])
    q_xy = cam[first, n, :2] / cam[first, n, 2:] * F + np.array([W / 2, H / 2])
    example = {
        "images_jpeg_bytes": jpegs,
        "queries_xyt": np.concatenate([q_xy, first[:, None]], -1),
        "tracks_XYZ": cam,
        "visibility": vis,
        "fx_fy_cx_cy": np.array([F, F, W / 2, H / 2]),
    }
    if E is not None:
        example["extrinsics_w2c"] = E
    example.update(extra or {})
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **example)
    return decoded


def test_tapvid3d_official_file_loads_without_pickle_and_reads(tmp_path):
    world, E, cam, vis = _scene()
    decoded = _write_adt_style(tmp_path / "adt" / "seq_0.npz", cam, vis, E)
    with np.load(tmp_path / "adt" / "seq_0.npz", allow_pickle=False) as d:  # the colab's plain np.load
        assert d["images_jpeg_bytes"].dtype.kind == "S" and d["images_jpeg_bytes"].shape == (3,)
    ds = TapVid3DDataset(str(tmp_path), max_side=None, num_views=3, num_queries=8)
    r = ds.load_frames(0, torch.arange(3))
    assert torch.allclose(r.images, torch.from_numpy(decoded).permute(0, 3, 1, 2).float() / 255)
    assert torch.allclose(r.tracks_3d, torch.from_numpy(world).float(), atol=1e-5)  # the world of extrinsics_w2c
    assert torch.equal(r.track_visible, torch.from_numpy(vis)) and r.track_valid.all()
    assert torch.allclose(r.intrinsics[0], torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]]))
    assert torch.allclose(r.extrinsics, torch.from_numpy(E).float()) and r.depth is None
    sub = ds.load_frames(0, torch.tensor([2]))
    assert torch.allclose(sub.tracks_3d[0], torch.from_numpy(world[2]).float(), atol=1e-5)
    validate_sample(ds[0])


def test_tapvid3d_static_camera_without_extrinsics_is_the_world(tmp_path):
    _, _, cam, vis = _scene()
    _write_adt_style(tmp_path / "pstudio_0.npz", cam, vis)  # Panoptic Studio: no extrinsics_w2c
    r = read_tapvid3d(tmp_path / "pstudio_0.npz")
    assert torch.allclose(r.tracks_3d, torch.from_numpy(cam).float(), atol=1e-6)
    assert torch.equal(r.extrinsics, torch.eye(4).repeat(3, 1, 1))


def test_worldtrack_file_without_queries_reads_with_depth(tmp_path):
    """St4RTrack data/construct_po_bench.py: np.savez_compressed of lists, no queries_xyt."""
    world, E, cam, vis = _scene(T=4, N=9, seed=2)
    jpegs, _ = _jpegs(4)
    depth = [np.full((H, W), 2.0 + t, np.float32) for t in range(4)]
    path = tmp_path / "po_mini" / "cab_0.npz"
    path.parent.mkdir()
    np.savez_compressed(
        path,
        images_jpeg_bytes=jpegs,
        tracks_XYZ=[c for c in cam],
        fx_fy_cx_cy=[F, F, W / 2, H / 2],
        visibility=[v for v in vis],
        depth_map=depth,
        extrinsics_w2c=[e for e in E],
    )
    ds = TapVid3DDataset(str(tmp_path), max_side=None, num_views=2, num_queries=8)
    assert ds.sequence_length(0) == 4
    r = ds.load_frames(0, torch.tensor([1, 3]))
    assert torch.allclose(r.tracks_3d, torch.from_numpy(world[[1, 3]]).float(), atol=1e-5)
    assert torch.allclose(r.depth, torch.stack([torch.full((H, W), 3.0), torch.full((H, W), 5.0)]))
    validate_sample(ds[0])


def test_tapvid3d_file_violating_the_layout_fails_naming_key_and_file(tmp_path):
    _, E, cam, vis = _scene()
    p = tmp_path / "bad.npz"
    _write_adt_style(p, cam, vis, E)
    a = dict(np.load(p))
    np.savez(p, **{k: v for k, v in a.items() if k != "visibility"})
    with pytest.raises(KeyError) as e:
        TapVid3DDataset(str(tmp_path), strict=True)
    assert "visibility" in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)
    with (
        pytest.warns(UserWarning, match="skipping .*bad.npz.*visibility"),
        pytest.raises(ValueError, match="no readable"),
    ):
        TapVid3DDataset(str(tmp_path))
    np.savez(p, **{**a, "visibility": a["visibility"][:, :3]})
    with pytest.raises(ValueError, match=r"bad\.npz: 'visibility' must have shape \(3, 12\)"):
        TapVid3DDataset(str(tmp_path), strict=True)
    np.savez(
        p, **{**a, "images_jpeg_bytes": np.stack([np.frombuffer(b[:50], np.uint8) for b in a["images_jpeg_bytes"]])}
    )
    with pytest.raises(ValueError, match=r"bad\.npz: 'images_jpeg_bytes' must be a \(T,\) bytes array"):
        TapVid3DDataset(str(tmp_path), strict=True)
    np.savez(p, **{**a, "images_jpeg_bytes": np.array([b"not a jpeg"] * 3)})
    with pytest.raises(ValueError, match=r"bad\.npz: 'images_jpeg_bytes'\[0\] is not a decodable JPEG"):
        read_tapvid3d(p)


@pytest.mark.parametrize("how", ["os.system", "builtins.open"])
def test_tapvid3d_crafted_pickle_runs_nothing(tmp_path, how):
    marker = tmp_path / "pwned"
    _, E, cam, vis = _scene()
    p = tmp_path / "clips" / "evil.npz"
    jpegs = np.empty(3, dtype=object)  # an object array: np.savez pickles it, crafted items included
    jpegs[:] = [creates(marker, how)] * 3
    _write_adt_style(p, cam, vis, E, extra={"images_jpeg_bytes": jpegs})
    with pytest.raises(ValueError) as e:
        TapVid3DDataset(str(tmp_path / "clips"), strict=True)
    msg = str(e.value)
    assert str(p) in msg and "'images_jpeg_bytes' is a pickled object array" in msg and "\n" not in msg
    with pytest.raises(ValueError, match="evil.npz"):
        read_tapvid3d(p)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        with pytest.raises(ValueError, match="no readable TAPVid-3D"):
            TapVid3DDataset(str(tmp_path / "clips"))
    assert any("pickled object array" in str(x.message) for x in w)
    # a crafted pickle under a key the reader never loads is never unpickled: the clip reads
    _write_adt_style(p, cam, vis, E, extra={"notes": np.array([creates(marker, how)], dtype=object)})
    r = read_tapvid3d(p)
    assert r.tracks_3d.shape == (3, 12, 3)
    assert not marker.exists()


def test_tapvid3d_export_writes_the_official_format_and_reads_back_the_generator_clip(tmp_path):
    clip = ex.synthetic_raw_clip(seed=4, num_views=3, height=20, width=28, num_tracks=40)
    p = ex.export_tapvid3d(clip, tmp_path)
    with np.load(p, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}  # every array loads without pickle
    assert arrays["images_jpeg_bytes"].dtype.kind == "S" and arrays["tracks_XYZ"].shape == (3, 40, 3)
    r = read_tapvid3d(p)
    assert (r.images - clip.images).abs().mean() < 0.06  # JPEG (4:2:0 chroma) on busy textures
    assert torch.allclose(r.depth, clip.depth)
    assert torch.allclose(r.intrinsics, clip.intrinsics, atol=1e-4)
    assert torch.allclose(r.extrinsics, clip.extrinsics, atol=1e-4)
    m = clip.track_valid
    assert torch.equal(r.track_valid[m], m[m])
    assert torch.allclose(clip.tracks_3d[m], r.tracks_3d[m], atol=1e-4)
    assert torch.equal(clip.track_visible, r.track_visible & clip.track_valid)
