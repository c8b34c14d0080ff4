"""CoTracker3-Kubric reader against files written the way the release's own code writes them; safe unpickling.

The fixture writer ``_write_official`` follows, field by field:

* kubric ``challenges/point_tracking/dataset.py`` (google-research/kubric @ 0ee21e2): ``get_camera_matrices``
  (lines 229-273: normalized intrinsics ``[[f/sw, 0, -0.5], [0, -f/sw*H/W, -0.5], [0, 0, -1]]``, ``matrix_world``
  from the (w,x,y,z) quaternion reordered to (x,y,z,w) and the position), ``project_point`` (lines 28-54:
  ``inv(matrix_world)``, then the intrinsics, divided by the third coordinate), the scaling of the [0, 1]
  projections by (W, H) (line 753, raster coordinates), ``reproject``'s depths (lines 144-150: distance
  between the point and the camera position) and the ``occluded`` flags (True = occluded);
* co-tracker issue #8 (``traj_annots = {"coords": data["target_points"], "visibility": data["occluded"]}``,
  saved with ``np.save``) and co-tracker ``cotracker/datasets/kubric_movif_dataset.py`` (@ 82e02e8, lines
  414-423: ``<seq>/<seq>.npy`` loaded with ``.item()``, frames from ``<seq>/frames``);
* co-tracker issue #153 for ``depths/%03d.npy``: float z-depth per frame.

Expected numbers come from the world points the fixture is built from, not from the reader.
"""

from __future__ import annotations

import pickle
import warnings

import cv2
import numpy as np
import pytest
import torch
from pickle_payloads import creates

from uq4r.data import format_writers as ex
from uq4r.data.kubric import KubricDataset, read_kubric_annotation
from uq4r.data.safe_pickle import UnsafePickleError, load_npy, safe_unpickle
from uq4r.data.sample import validate_sample

FOCAL, SENSOR = 35.0, 32.0  # mm, MOVi's defaults


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Hamilton quaternion (x, y, z, w) -> rotation, as tensorflow_graphics rotation_matrix_3d.from_quaternion."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _kubric_camera(positions: np.ndarray, quats_wxyz: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """dataset.py get_camera_matrices: normalized intrinsics (3,3) and matrix_world (T,4,4)."""
    fx = FOCAL / SENSOR
    fy = FOCAL / SENSOR * H / W
    intr = np.array([[fx, 0.0, -0.5], [0.0, -fy, -0.5], [0.0, 0.0, -1.0]])
    mw = np.tile(np.eye(4), (len(positions), 1, 1))
    for t, (p, q) in enumerate(zip(positions, quats_wxyz)):
        mw[t, :3, :3] = _quat_xyzw_to_matrix(np.concatenate([q[1:], q[:1]]))
        mw[t, :3, 3] = p
    return intr, mw


def _write_official(seq_dir, world, positions, quats_wxyz, occluded, H=24, W=24, depth_z=None, extra=None):
    """One sequence as the release holds it; ``world`` (T,N,3) Kubric world points. -> (coords, distances)."""
    T = len(positions)
    intr, mw = _kubric_camera(positions, quats_wxyz, H, W)
    homo = np.concatenate([world, np.ones_like(world[..., :1])], -1)
    cam = np.einsum("tij,tnj->tni", np.linalg.inv(mw), homo)  # project_point: inv(matrix_world) ...
    proj = np.einsum("ij,tnj->tni", intr, cam[..., :3])  # ... then the intrinsics (with a zero 4th column)
    image01 = proj[..., :2] / proj[..., 2:3]
    coords = image01 * np.array([W, H])  # line 753: all_reproj * (W, H) -> raster coordinates
    dist = np.linalg.norm(world - positions[:, None], axis=-1)  # reproject: distance to the camera centre
    seq_dir.mkdir(parents=True)
    (seq_dir / "frames").mkdir()
    (seq_dir / "depths").mkdir()
    rng = np.random.default_rng(0)
    for t in range(T):
        cv2.imwrite(str(seq_dir / "frames" / f"{t:03d}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        z = np.full((H, W), 7.0 + t) if depth_z is None else depth_z[t]
        np.save(seq_dir / "depths" / f"{t:03d}.npy", z.astype(np.float64))
    ann = {
        "coords": np.transpose(coords, (1, 0, 2)).astype(np.float32),  # (N,T,2) as target_points
        "visibility": np.transpose(occluded),  # (N,T) the 'occluded' flags
        "coords_depth": np.transpose(dist).astype(np.float32),
        "depth": np.zeros((T, H, W, 1), np.float32),
        "segmentations": np.zeros((T, H, W, 1), np.uint8),
        "camera": {
            "focal_length": np.float32(FOCAL),
            "sensor_width": np.float32(SENSOR),
            "field_of_view": np.float32(2 * np.arctan(SENSOR / 2 / FOCAL)),
            "positions": positions.astype(np.float32),
            "quaternions": quats_wxyz.astype(np.float32),
        },
        "metadata": {"height": H, "width": W, "num_frames": T, "depth_range": np.array([0.0, 100.0])},
        **(extra or {}),
    }
    np.save(seq_dir / f"{seq_dir.name}.npy", ann)  # np.save pickles the dict (allow_pickle defaults to True)
    return coords, dist


def _random_scene(T=3, N=50, seed=1):
    """A camera flying past points in front of it: positions (T,3), quaternions (T,4) wxyz, world (T,N,3)."""
    rng = np.random.default_rng(seed)
    positions = np.stack([np.array([0.5 * t, -0.2 * t, 0.1 * t]) for t in range(T)])
    ang = 0.15 * np.arange(T)  # yaw about world z, plus a fixed tilt about x (cos/sin half angles)
    qz = np.stack([np.cos(ang / 2), np.zeros(T), np.zeros(T), np.sin(ang / 2)], -1)
    qx = np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0])

    def mul(a, b):  # Hamilton product, (w,x,y,z)
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ]
        )

    quats = np.stack([mul(q, qx) for q in qz])
    world = np.empty((T, N, 3))
    base = rng.uniform([-1.5, -1.5, -9.0], [1.5, 1.5, -5.0], (N, 3))  # in front (-z) of the first camera
    for t in range(T):
        R = _quat_xyzw_to_matrix(np.concatenate([quats[t, 1:], quats[t, :1]]))
        world[t] = base @ R.T + positions[t] + 0.05 * t  # seen by every camera, drifting a little
    occluded = rng.random((T, N)) < 0.3
    return positions, quats, world, occluded


def _read(root, **kw):
    ds = KubricDataset(str(root), max_side=None, num_views=3, num_queries=16, **kw)
    return ds, ds.load_frames(0, torch.arange(ds.sequence_length(0)))


def test_kubric_official_layout_reads_tracks_cameras_and_depth(tmp_path):
    positions, quats, world, occluded = _random_scene()
    z = np.stack([np.linspace(1, 9, 24 * 24).reshape(24, 24) + t for t in range(3)])
    coords, _ = _write_official(tmp_path / "0007", world, positions, quats, occluded, depth_z=z)
    ds, r = _read(tmp_path)
    assert r.name == "0007" and r.images.shape == (3, 3, 24, 24)
    fx = FOCAL / SENSOR * 24  # kubric core/cameras.py: focal / sensor width * image width, square pixels
    K = torch.tensor([[fx, 0, 11.5], [0, fx, 11.5], [0, 0, 1.0]])
    assert torch.allclose(r.intrinsics, K.expand(3, 3, 3), atol=1e-5)
    assert torch.allclose(r.tracks_3d, torch.from_numpy(world).float(), atol=2e-4)  # Kubric world, metres
    assert r.track_valid.all()
    assert torch.allclose(r.tracks_2d, torch.from_numpy(coords - 0.5).float(), atol=1e-4)  # raster -> centres
    inside = torch.from_numpy(((coords >= 0) & (coords <= 23)).all(-1))
    assert torch.equal(r.track_visible, torch.from_numpy(~occluded) & inside)  # occlusion flags inverted
    assert torch.allclose(r.depth, torch.from_numpy(z).float())  # depths/ are z already
    cam_centre = r.extrinsics[:, :3, :3] @ torch.from_numpy(positions).float()[..., None] + r.extrinsics[:, :3, 3:]
    assert cam_centre.abs().max() < 1e-5  # the camera position maps to each camera's origin
    validate_sample(ds[0])


def test_kubric_camera_conversion_projects_tracks_onto_coords(tmp_path):
    """Blender c2w (w,x,y,z) + focal/sensor -> our OpenCV K, world-to-camera E: projections land on coords."""
    positions, quats, world, occluded = _random_scene(T=4, N=80, seed=3)
    coords, dist = _write_official(tmp_path / "0001", world, positions, quats, occluded)
    _, r = _read(tmp_path)
    cam = (
        torch.einsum("tij,tnj->tni", r.extrinsics[:, :3, :3].double(), torch.from_numpy(world))
        + r.extrinsics[:, None, :3, 3].double()
    )
    assert (cam[..., 2] > 0).all()  # OpenCV: in front = +z
    px = torch.einsum("tij,tnj->tni", r.intrinsics.double(), cam)
    px = px[..., :2] / px[..., 2:]
    assert torch.allclose(px + 0.5, torch.from_numpy(coords), atol=1e-3)
    assert torch.allclose(cam.norm(dim=-1), torch.from_numpy(dist), atol=1e-3)


def test_kubric_camera_axes_hand_computed(tmp_path):
    """Identity pose: Blender looks down -z with +y up; a point up in the world appears above the centre."""
    world = np.array([[[0.0, 0.0, -5.0], [1.0, 0.0, -5.0], [0.0, 1.0, -5.0]]])
    _write_official(tmp_path / "0000", world, np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3), bool))
    _, r = _read(tmp_path)
    f = 35.0 / 32.0 * 24
    want = torch.tensor([[11.5, 11.5], [11.5 + f / 5, 11.5], [11.5, 11.5 - f / 5]])
    assert torch.allclose(r.tracks_2d[0], want, atol=1e-4)
    assert torch.allclose(r.extrinsics[0], torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0])), atol=1e-6)
    assert torch.allclose(r.tracks_3d[0], torch.from_numpy(world[0]).float(), atol=1e-5)


def test_kubric_visibility_flag_option_and_depth_is_distance(tmp_path):
    positions, quats, world, occluded = _random_scene(T=2, N=20)
    g = np.stack(np.meshgrid(np.arange(24.0), np.arange(24.0), indexing="xy"), -1)
    ray = np.concatenate([(g - 11.5) / (35.0 / 32.0 * 24), np.ones((24, 24, 1))], -1)
    z = np.full((2, 24, 24), 6.0)
    coords, _ = _write_official(
        tmp_path / "a", world, positions, quats, occluded, depth_z=z * np.linalg.norm(ray, axis=-1)
    )
    _, r = _read(tmp_path, visibility_is_occlusion=False, depth_is_distance=True)
    inside = torch.from_numpy(((coords >= 0) & (coords <= 23)).all(-1))
    assert torch.equal(r.track_visible, torch.from_numpy(occluded) & inside)
    assert torch.allclose(r.depth, torch.full((2, 24, 24), 6.0), atol=1e-5)


def test_kubric_file_violating_the_layout_fails_naming_key_and_file(tmp_path):
    positions, quats, world, occluded = _random_scene(T=2, N=10)
    _write_official(tmp_path / "0003", world, positions, quats, occluded)
    npy = tmp_path / "0003" / "0003.npy"
    ann = load_npy(npy)
    del ann["coords_depth"]
    np.save(npy, ann)
    with pytest.raises(KeyError) as e:
        KubricDataset(str(tmp_path), strict=True)
    msg = str(e.value)
    assert "coords_depth" in msg and str(npy) in msg and "\n" not in msg
    with (
        pytest.warns(UserWarning, match="skipping .*0003.*coords_depth"),
        pytest.raises(ValueError, match="no readable"),
    ):
        KubricDataset(str(tmp_path))
    ann["coords_depth"] = np.ones((10, 5), np.float32)  # wrong T
    np.save(npy, ann)
    with pytest.raises(ValueError, match=r"0003\.npy: 'coords_depth' must be .*\(10, 2\)"):
        read_kubric_annotation(npy)
    ann["coords_depth"] = np.ones((10, 2), np.float32)
    del ann["camera"]["quaternions"]
    np.save(npy, ann)
    with pytest.raises(KeyError, match="'camera' is missing key.*quaternions"):
        read_kubric_annotation(npy)


def test_kubric_build_checks_the_first_annotation_or_all(tmp_path):
    for name in ("0000", "0001"):
        positions, quats, world, occluded = _random_scene(T=2, N=10)
        _write_official(tmp_path / name, world, positions, quats, occluded)
    npy = tmp_path / "0001" / "0001.npy"
    ann = load_npy(npy)
    ann["visibility"] = ann["visibility"][:3]
    np.save(npy, ann)
    ds = KubricDataset(str(tmp_path), strict=True, max_side=None, num_views=2, num_queries=8)
    assert len(ds.sequences) == 2  # only the first annotation is read at build
    with pytest.raises(ValueError, match=r"0001\.npy: 'visibility' must be"):
        ds.load_frames(1, torch.arange(2))
    with pytest.raises(ValueError, match=r"0001\.npy: 'visibility'"):
        KubricDataset(str(tmp_path), strict=True, check_annotations=True)


@pytest.mark.parametrize("how", ["os.system", "builtins.open"])
def test_kubric_crafted_pickle_runs_nothing(tmp_path, how):
    marker = tmp_path / "pwned"
    positions, quats, world, occluded = _random_scene(T=2, N=10)
    _write_official(tmp_path / "0000", world, positions, quats, occluded, extra={"metadata": creates(marker, how)})
    npy = tmp_path / "0000" / "0000.npy"
    with pytest.raises(UnsafePickleError) as e:
        KubricDataset(str(tmp_path), strict=True)
    msg = str(e.value)
    assert str(npy) in msg and "refusing to unpickle global" in msg and "\n" not in msg
    assert ("system" in msg) if how == "os.system" else ("builtins.open" in msg or "io.open" in msg)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        with pytest.raises(ValueError, match="no readable Kubric"):
            KubricDataset(str(tmp_path))
    assert any("refusing" in str(x.message) for x in w)
    assert not marker.exists()
    with pytest.raises(ValueError):  # np.load without pickles refuses the file too
        np.load(npy, allow_pickle=False)


def test_safe_unpickle_rebuilds_numpy_and_containers_only():
    obj = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": [np.int64(3), np.float32(2.5), np.bool_(True), "text", b"raw", None, (1, 2.0)],
        "c": {"nested": np.array(["x", "yz"]), "fortran": np.asfortranarray(np.eye(3))},
        "d": np.array([(1, 2.0)], dtype=[("i", "<i4"), ("f", "<f8")]),
    }
    for protocol in (2, 3, 4, 5):
        got = safe_unpickle(pickle.dumps(obj, protocol=protocol), "mem")
        assert np.array_equal(got["a"], obj["a"]) and got["a"].dtype == np.float32
        assert got["b"] == obj["b"] and type(got["b"][0]) is np.int64
        assert np.array_equal(got["c"]["fortran"], np.eye(3)) and got["d"]["f"][0] == 2.0
    with pytest.raises(UnsafePickleError, match="mem: refusing to unpickle global 'collections.OrderedDict'"):
        import collections

        safe_unpickle(pickle.dumps(collections.OrderedDict(a=1)), "mem")
    with pytest.raises(ValueError, match="mem: not a readable pickle"):
        safe_unpickle(b"\x80\x04garbage", "mem")


def test_kubric_export_writes_the_release_layout_and_reads_back_the_generator_clip(tmp_path):
    clip = ex.synthetic_raw_clip(seed=4, num_views=3, height=20, width=28, num_tracks=40)
    seq = ex.export_kubric(clip, tmp_path)
    ann = read_kubric_annotation(seq / f"{seq.name}.npy")
    assert {"coords", "visibility", "coords_depth", "camera"} <= set(ann) and "tracks_3d" not in ann
    assert len(list((seq / "depths").glob("*.npy"))) == 3 and len(list((seq / "frames").glob("*.png"))) == 3
    _, r = _read(tmp_path)
    assert (r.images - clip.images).abs().max() <= 1.0 / 255 + 1e-6
    assert torch.allclose(r.intrinsics, clip.intrinsics, atol=1e-4)
    assert torch.allclose(r.extrinsics, clip.extrinsics, atol=1e-4)
    m = clip.track_valid
    assert torch.equal(r.track_valid, m)
    assert torch.allclose(r.tracks_3d[m], clip.tracks_3d[m], atol=1e-4)
    assert torch.allclose(r.tracks_2d[m], clip.tracks_2d[m], atol=1e-4)
    inside = (clip.tracks_2d[..., 0] <= 28 - 1.5) & (clip.tracks_2d[..., 1] <= 20 - 1.5)  # co-tracker's crop test
    inside &= (clip.tracks_2d >= -0.5).all(-1)
    assert torch.equal(r.track_visible, clip.track_visible & m & inside)
    assert torch.allclose(r.depth, clip.depth)
