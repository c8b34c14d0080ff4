"""Hypersim reader against files written the way apple/ml-hypersim stores them.

Fixtures follow the release (``README.md``, "Working with the Hypersim Dataset"): one ``dataset`` array
per HDF5 file, ``depth_meters`` float16 gzip distances to the optical centre with NaN where nothing is
hit, camera-to-world ``(N,3,3)`` float64 orientations (+y up, looking along -z) and ``(N,3)`` positions in
asset units, ``_detail/metadata_scene.csv`` as ``generate_scene_metadata_from_vrscene.py`` writes it, and
``contrib/mikeroberts3000/metadata_camera_parameters.csv`` rows. The tilt-shift scene ai_037_002's
``M_proj`` and ``M_cam_from_uv`` below are that file's numbers. Expected pixels come from the rays of
``contrib/mikeroberts3000/jupyter/01_casting_rays_that_match_hypersim_images.ipynb``
(``R_world_from_cam @ M_cam_from_uv @ (u, v, 1)``), a different matrix than the reader uses.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")

from uq4r.data.hypersim import HypersimDataset, projection_to_intrinsics  # noqa: E402
from uq4r.data.sample import validate_sample  # noqa: E402

# metadata_camera_parameters.csv, scene ai_037_002 (horizontal_offset 0.06, lens_shift -0.0093, vertical_offset -0.08)
M_PROJ_037_002 = np.array(
    [
        [1.7253062268275619, 0.001113868662274642, -0.11942983282195321, 0.0],
        [0.0, 2.2985281393428907, 0.21231970279458348, 0.0],
        [0.0, 0.009300822120943601, -0.9972411188430887, -2.002002002002002],
        [0.0, 0.009282239059762895, -0.9952486290951505, 0.0],
    ]
)
M_CAM_FROM_UV_037_002 = np.array(
    [
        [0.579607251426182, 0.0, -0.06955286861651404],
        [0.0, 0.4346865334657201, 0.09273312506660672],
        [-0.0, 0.004054126980668954, -1.003909173803896],
    ]
)
H, W = 48, 64  # 4:3 like the release's 768 x 1024; NDC matrices do not depend on the pixel count
SCALE = 0.01  # meters_per_asset_unit
CENTRE = np.array([2.9, -443.6, 97.6])  # asset units
PIX, DIST = (40, 13), 3.7  # column, row of the known point and its distance (m) in frame 1


def _c2w(frame: int) -> np.ndarray:
    """Camera-to-world orientation of the fixture (Hypersim axes): pitched up 89.5 deg, yawed 10 deg per frame."""
    a, b = math.radians(89.5), math.radians(10.0 * frame)
    Rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    Rz = np.array([[math.cos(b), -math.sin(b), 0], [math.sin(b), math.cos(b), 0], [0, 0, 1]])
    return Rz @ Rx


def _uv(i: float, j: float) -> np.ndarray:
    """Notebook 01's uv of pixel centre (i, j): u = -1 + (2i+1)/W, v = 1 - (2j+1)/H."""
    return np.array([-1 + (2 * i + 1) / W, 1 - (2 * j + 1) / H, 1.0])


def _centre(frame: int) -> np.ndarray:
    return CENTRE + np.array([10.0 * frame, 0.0, 0.0])


def _known_point() -> np.ndarray:
    """World point (metres) at distance DIST along notebook 01's ray through PIX in frame 1."""
    d = _c2w(1) @ M_CAM_FROM_UV_037_002 @ _uv(*PIX)
    return _centre(1) * SCALE + DIST * d / np.linalg.norm(d)


def _h5(path, data, **kw) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.create_dataset("dataset", data=data, **kw)


def write_scene(root, scene: str = "ai_037_002", frames: int = 3, with_csv: bool = True) -> None:
    """One unzipped scene (cam_00) plus the contrib camera-parameter CSV at root."""
    s = root / scene
    (s / "_detail").mkdir(parents=True, exist_ok=True)
    (s / "_detail" / "metadata_scene.csv").write_text(
        f"parameter_name,parameter_value\nmeters_per_asset_unit,{SCALE}\n"
    )
    _h5(s / "_detail" / "cam_00" / "camera_keyframe_orientations.hdf5", np.stack([_c2w(f) for f in range(frames)]))
    _h5(s / "_detail" / "cam_00" / "camera_keyframe_positions.hdf5", np.stack([_centre(f) for f in range(frames)]))
    rng = np.random.default_rng(1)
    for f in range(frames):
        dist = np.full((H, W), 2.0 + f, np.float32)
        dist[:4] = np.nan  # a window: no geometry
        if f == 1:
            dist[PIX[1], PIX[0]] = DIST
        _h5(
            s / "images" / "scene_cam_00_geometry_hdf5" / f"frame.{f:04d}.depth_meters.hdf5",
            dist.astype(np.float16),
            compression="gzip",
        )
        prev = s / "images" / "scene_cam_00_final_preview"
        prev.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(prev / f"frame.{f:04d}.tonemap.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    if with_csv:
        cols = [
            "scene_name",
            "settings_output_img_height",
            "settings_output_img_width",
            "settings_units_info_meters_scale",
        ]
        cols += [f"M_proj_{r}{c}" for r in range(4) for c in range(4)]
        vals = [scene, f"{H:.1f}", f"{W:.1f}", str(SCALE)] + [repr(float(v)) for v in M_PROJ_037_002.reshape(-1)]
        (root / "metadata_camera_parameters.csv").write_text(",".join(cols) + "\n" + ",".join(vals) + "\n")


@pytest.fixture()
def scene(tmp_path):
    write_scene(tmp_path)
    return tmp_path


def test_intrinsics_from_m_proj_match_the_official_rays_and_default():
    K, R = projection_to_intrinsics(M_PROJ_037_002, 1024, 768)
    jj, ii = np.meshgrid(np.arange(0, 768, 37), np.arange(0, 1024, 41), indexing="ij")
    uv = np.stack([-1 + (2 * ii + 1) / 1024, 1 - (2 * jj + 1) / 768, np.ones(ii.shape)], -1)
    rays_cv = (uv @ M_CAM_FROM_UV_037_002.T) * np.array([1.0, -1.0, -1.0])
    pix = rays_cv @ (K.double() @ R.double()).numpy().T
    assert np.abs(pix[..., 0] / pix[..., 2] - ii).max() < 1e-3 and np.abs(pix[..., 1] / pix[..., 2] - jj).max() < 1e-3
    assert abs(K[0, 1].item()) < 1e-6 and torch.det(R).item() == pytest.approx(1.0, abs=1e-6)
    # the usual OpenGL matrix of a 60 deg camera (ai_001_001's row): fx = 1024 / (2 tan 30 deg), centre 511.5, 383.5
    f = 1.0 / math.tan(math.pi / 6)
    M = np.array([[f, 0, 0, 0], [0, f * 4 / 3, 0, 0], [0, 0, -1.002002002, -2.002002002], [0, 0, -1, 0]])
    K, R = projection_to_intrinsics(M, 1024, 768)
    assert K.reshape(-1).tolist() == pytest.approx([886.8100, 0, 511.5, 0, 886.8100, 383.5, 0, 0, 1], abs=1e-3)
    assert torch.allclose(R, torch.eye(3), atol=1e-7)


def test_known_point_projects_to_its_pixel_and_distance_becomes_z(scene):
    clip = HypersimDataset(str(scene)).load_frames(0, torch.arange(3))
    X = torch.tensor([*_known_point(), 1.0], dtype=torch.float64)
    cam = clip.extrinsics[1].double() @ X
    pix = clip.intrinsics[1].double() @ cam[:3]
    assert (pix[:2] / pix[2]).tolist() == pytest.approx(list(PIX), abs=1e-3)
    assert cam[:3].norm().item() == pytest.approx(DIST, rel=1e-6)
    assert clip.depth[1, PIX[1], PIX[0]].item() == pytest.approx(cam[2].item(), rel=1e-3)  # float16 distance
    assert cam[2].item() < DIST  # planar z, not the distance
    assert not clip.depth_valid[:, :4].any() and clip.depth_valid[:, 4:].all() and clip.static_scene


def test_without_the_csv_the_default_60_degree_camera_is_used(tmp_path):
    write_scene(tmp_path, scene="ai_001_001", with_csv=False)
    with pytest.warns(UserWarning, match="default 60 deg"):
        ds = HypersimDataset(str(tmp_path))
    K = ds.load_frames(0, torch.tensor([0])).intrinsics[0]
    assert K[0, 0].item() == pytest.approx(W / (2 * math.tan(math.pi / 6)), rel=1e-6)
    assert K[:2, 2].tolist() == pytest.approx([(W - 1) / 2, (H - 1) / 2])


def test_layout_violations_fail_with_the_file_and_key(scene):
    geo = scene / "ai_037_002" / "images" / "scene_cam_00_geometry_hdf5"
    with h5py.File(geo / "frame.0002.depth_meters.hdf5", "w") as f:
        f.create_dataset("depth", data=np.ones((H, W), np.float16))
    ds = HypersimDataset(str(scene), strict=True, max_side=None)
    with pytest.raises(KeyError, match=r"frame\.0002\.depth_meters\.hdf5: no 'dataset' array") as e:
        ds.load_frames(0, torch.tensor([2]))
    assert "\n" not in str(e.value)
    _h5(scene / "ai_037_002" / "_detail" / "cam_00" / "camera_keyframe_positions.hdf5", np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"cam_00: camera_keyframe_orientations \(3, 3, 3\) / positions \(3, 4\)"):
        HypersimDataset(str(scene), strict=True)
    (scene / "ai_037_002" / "_detail" / "metadata_scene.csv").write_text("parameter_name,parameter_value\n")
    with pytest.warns(UserWarning, match="skipping"), pytest.raises(ValueError, match="no readable Hypersim"):
        HypersimDataset(str(scene))


def test_static_scene_samples_have_cross_view_targets(scene):
    ds = HypersimDataset(str(scene), num_views=3, num_queries=96, max_side=None, multiple=1, max_stride=1)
    s = ds[0]
    validate_sample(s)
    cross = s["query_s"] != s["query_t"]
    assert s["dataset"] == "hypersim" and cross.any() and s["query_valid"].all()


def test_preview_kind_selects_the_images(scene):
    prev = scene / "ai_037_002" / "images" / "scene_cam_00_final_preview"
    for p in sorted(prev.glob("*.tonemap.jpg")):
        p.rename(p.with_name(p.name.replace(".tonemap.", ".color.")))
    assert HypersimDataset(str(scene), preview="color").sequence_length(0) == 3
    with pytest.raises(ValueError, match=r"tonemap.*scene_cam_00_final_preview"):
        HypersimDataset(str(scene), strict=True)


def test_split_keeps_the_released_frames_of_its_partition(scene):
    # evermotion_dataset/analysis/metadata_images_split_scene_v1.csv columns and values
    (scene / "metadata_images_split_scene_v1.csv").write_text(
        "scene_name,camera_name,frame_id,included_in_public_release,exclude_reason,split_partition_name\n"
        "ai_037_002,cam_00,0,True,,train\n"
        "ai_037_002,cam_00,1,False,OUTSIDE VIEWING AREA (BAD TRAJECTORY),\n"
        "ai_037_002,cam_00,2,True,,train\n"
    )
    ds = HypersimDataset(str(scene), split="train")
    assert [p.name for p in ds.sequences[0][1]] == ["frame.0000.tonemap.jpg", "frame.0002.tonemap.jpg"]
    clip = ds.load_frames(0, torch.arange(2))
    full = HypersimDataset(str(scene)).load_frames(0, torch.tensor([0, 2]))
    assert torch.equal(clip.extrinsics, full.extrinsics)  # frame 2 keeps keyframe 2
    with pytest.raises(ValueError, match="no released images in split 'val'"):
        HypersimDataset(str(scene), split="val")
