"""Virtual KITTI 2 reader against files written the way the release stores them.

Fixtures follow the release as its public loaders read it: ``depth_%05d.png`` uint16 centimetres with
65535 at the 655.35 m far plane (google-research ``factors_of_influence/fids/datasets/vkitti2.py``),
``flow_%05d.png`` uint16 B, G, R with B = valid flag and (R, G) = ((u / (W-1) + 1) / 2, (v / (H-1) + 1) / 2)
* (2**16 - 1) (TRI-ML/vidar ``vidar/datasets/VKITTI2Dataset.py``), and ``intrinsic.txt`` /
``extrinsic.txt`` with one header line and rows "frame cameraID ..." interleaving both cameras per
frame (vidar reads row ``2 * frame + camera``; facebookresearch/vggt ``training/data/datasets/vkitti.py``
uses the 4x4 as the OpenCV world-to-camera matrix). Expected numbers are worked out here by hand.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from uq4r.data.sample import validate_sample
from uq4r.data.vkitti2 import VKITTI2Dataset, read_vkitti2_depth, read_vkitti2_flow

H, W = 20, 32
FX, FY, CX, CY = 30.0, 30.0, 15.5, 9.5  # pixel centres at integers, as the release's 620.5 for 1242 columns
PIX, Z = (12, 7), 8.37  # the known point sits at column 12, row 7, 8.37 m in front of Camera_0 at frame 1
INTR_HEADER = "frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]"
EXTR_HEADER = "frame cameraID r1,1 r1,2 r1,3 t1 r2,1 r2,2 r2,3 t2 r3,1 r3,2 r3,3 t3 0 0 0 1"


def _w2c(frame: int, camera: int) -> np.ndarray:
    """World-to-camera of the fixture: yaw of 5 deg per frame, 1.5 m forward per frame, 0.53 m stereo baseline."""
    a = math.radians(5.0 * frame)
    E = np.eye(4)
    E[:3, :3] = [[math.cos(a), 0.0, -math.sin(a)], [0.0, 1.0, 0.0], [math.sin(a), 0.0, math.cos(a)]]
    E[:3, 3] = [-0.53 * camera, 0.2, -1.5 * frame]
    return E


def _known_point() -> np.ndarray:
    """World point seen by Camera_0 of frame 1 at PIX, depth Z (independent of the reader)."""
    x, y = PIX
    cam = np.array([(x - CX) / FX * Z, (y - CY) / FY * Z, Z, 1.0])
    return (np.linalg.inv(_w2c(1, 0)) @ cam)[:3]


def write_release(var, frames: int = 3) -> None:
    """One ``SceneXX/<variation>`` folder as in vkitti_2.0.3_{rgb,depth,forwardFlow,textgt}."""
    rng = np.random.default_rng(0)
    for cam in (0, 1):
        for d in ("rgb", "depth", "forwardFlow"):
            (var / "frames" / d / f"Camera_{cam}").mkdir(parents=True, exist_ok=True)
        for f in range(frames):
            rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            cv2.imwrite(str(var / "frames" / "rgb" / f"Camera_{cam}" / f"rgb_{f:05d}.jpg"), rgb)
            cm = np.full((H, W), 1000 + 100 * f, np.uint16)  # 10 m + 1 m per frame
            cm[:3] = 65535  # sky rows at the far plane
            if (f, cam) == (1, 0):
                cm[PIX[1], PIX[0]] = round(Z * 100)
            cv2.imwrite(str(var / "frames" / "depth" / f"Camera_{cam}" / f"depth_{f:05d}.png"), cm)
    rows_k, rows_e = [INTR_HEADER], [EXTR_HEADER]
    for f in range(frames):
        for cam in (0, 1):
            rows_k.append(f"{f} {cam} {FX} {FY} {CX} {CY}")
            rows_e.append(f"{f} {cam} " + " ".join(f"{v:.10g}" for v in _w2c(f, cam).reshape(-1)))
    (var / "intrinsic.txt").write_text("\n".join(rows_k) + "\n")
    (var / "extrinsic.txt").write_text("\n".join(rows_e) + "\n")


@pytest.fixture()
def release(tmp_path):
    write_release(tmp_path / "Scene01" / "clone")
    return tmp_path


def test_depth_is_centimetres_and_the_far_plane_is_invalid(tmp_path):
    raw = np.array([[1234, 65535], [1, 0]], np.uint16)
    cv2.imwrite(str(tmp_path / "depth_00000.png"), raw)
    d, v = read_vkitti2_depth(tmp_path / "depth_00000.png")
    assert d[0, 0].item() == pytest.approx(12.34) and d[1, 0].item() == pytest.approx(0.01)
    assert v.tolist() == [[True, False], [True, False]]  # 65535 = sky / clipped, 0 = no value


def test_flow_png_decodes_a_known_value(tmp_path):
    u, v = 10.5, -3.25  # pixels, in a 32 x 20 image: normalized by W - 1 = 31 and H - 1 = 19
    r = round((u / 31 + 1) / 2 * 65535)
    g = round((v / 19 + 1) / 2 * 65535)
    bgr = np.zeros((H, W, 3), np.uint16)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 1, g, r
    bgr[0, 0, 0] = 0  # invalid flag
    cv2.imwrite(str(tmp_path / "flow_00000.png"), bgr)
    flow, valid = read_vkitti2_flow(tmp_path / "flow_00000.png")
    assert flow.shape == (H, W, 2) and not valid[0, 0] and valid[1:].all()
    assert flow[5, 5, 0].item() == pytest.approx(u, abs=31 / 65535) and flow[5, 5, 1].item() == pytest.approx(
        v, abs=19 / 65535
    )
    assert flow[0, 0].tolist() == [0.0, 0.0]


def test_known_point_projects_to_its_pixel_and_depth_matches(release):
    ds = VKITTI2Dataset(str(release))
    clip = ds.load_frames(0, torch.arange(3))
    X = torch.tensor([*_known_point(), 1.0], dtype=torch.float64)
    cam = clip.extrinsics[1].double() @ X
    pix = clip.intrinsics[1].double() @ cam[:3]
    assert (pix[:2] / pix[2]).tolist() == pytest.approx(list(PIX), abs=1e-3)
    assert clip.depth[1, PIX[1], PIX[0]].item() == pytest.approx(cam[2].item(), abs=0.005)  # 1 cm quantization
    assert clip.depth[2, 10, 10].item() == pytest.approx(12.0) and not clip.depth_valid[:, :3].any()
    assert clip.images.shape == (3, 3, H, W) and not clip.static_scene


def test_camera_1_reads_its_own_rows(release):
    c0 = VKITTI2Dataset(str(release)).load_frames(0, torch.tensor([2]))
    c1 = VKITTI2Dataset(str(release), camera=1).load_frames(0, torch.tensor([2]))
    assert torch.allclose(c1.extrinsics[0].double(), torch.from_numpy(_w2c(2, 1)), atol=1e-6)
    assert c1.extrinsics[0, 0, 3].item() - c0.extrinsics[0, 0, 3].item() == pytest.approx(-0.53)


def test_per_modality_folders_and_forward_flow(tmp_path):
    """The archives extracted each into its own vkitti_2.0.3_<modality>/ folder read the same."""
    write_release(tmp_path / "merged" / "Scene02" / "fog", frames=2)
    for m, sub in (("rgb", "frames/rgb"), ("depth", "frames/depth"), ("forwardFlow", "frames/forwardFlow")):
        dst = tmp_path / "split" / f"vkitti_2.0.3_{m}" / "Scene02" / "fog" / sub
        dst.parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "merged" / "Scene02" / "fog" / sub).rename(dst)
    text = tmp_path / "split" / "vkitti_2.0.3_textgt" / "Scene02" / "fog"
    text.mkdir(parents=True)
    for f in ("intrinsic.txt", "extrinsic.txt"):
        (tmp_path / "merged" / "Scene02" / "fog" / f).rename(text / f)
    flow = np.zeros((H, W, 3), np.uint16)
    flow[..., 0], flow[..., 1:] = 1, 32768  # zero motion (32767.5 is exactly 0: half a unit off)
    cv2.imwrite(
        str(tmp_path / "split" / "vkitti_2.0.3_forwardFlow/Scene02/fog/frames/forwardFlow/Camera_0/flow_00000.png"),
        flow,
    )
    ds = VKITTI2Dataset(str(tmp_path / "split"))
    assert ds.sequences[0][0] == "Scene02/fog" and ds.sequence_length(0) == 2
    f, v = ds.load_flow(0, 0)
    assert v.all() and f.abs().max().item() < 31 / 65535 + 1e-6
    with pytest.raises(FileNotFoundError, match="flow_00001.png"):
        ds.load_flow(0, 1)


def test_a_broken_extrinsic_row_is_named(release):
    path = release / "Scene01" / "clone" / "extrinsic.txt"
    lines = path.read_text().splitlines()
    lines[3] = lines[3].rsplit(" ", 1)[0]  # frame 1 camera 0: 17 values
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"extrinsic\.txt: line 4 has 17 values, expected 18") as e:
        VKITTI2Dataset(str(release), strict=True)
    assert "\n" not in str(e.value)
    with pytest.warns(UserWarning, match="skipping"), pytest.raises(ValueError, match="no readable VKITTI2"):
        VKITTI2Dataset(str(release))


def test_missing_depth_and_missing_frame_rows_are_named(release):
    var = release / "Scene01" / "clone"
    (var / "frames" / "depth" / "Camera_0" / "depth_00002.png").unlink()
    with pytest.raises(FileNotFoundError, match="depth_00002.png"):
        VKITTI2Dataset(str(release), strict=True)
    (var / "frames" / "rgb" / "Camera_0" / "rgb_00002.jpg").unlink()
    (var / "intrinsic.txt").write_text(INTR_HEADER + "\n0 0 30 30 15.5 9.5\n")
    with pytest.raises(KeyError, match=r"intrinsic\.txt: no row for frame\(s\) \[1\]"):
        VKITTI2Dataset(str(release), strict=True)


def test_samples_are_self_pairs_of_a_dynamic_scene(release):
    ds = VKITTI2Dataset(str(release), num_views=3, num_queries=64, max_side=None, multiple=1)
    s = ds[0]
    validate_sample(s)
    assert s["dataset"] == "vkitti2" and torch.equal(s["query_s"], s["query_t"]) and s["query_valid"].all()


def _flow_png(path, u: np.ndarray, v: np.ndarray, valid: np.ndarray) -> None:
    """The release's flow encoding: B = valid, G = v, R = u, each ((x / (size-1)) + 1) / 2 * (2**16 - 1)."""
    bgr = np.zeros((H, W, 3), np.uint16)
    bgr[..., 0] = valid
    bgr[..., 1] = np.round((v / (H - 1) + 1) / 2 * 65535)
    bgr[..., 2] = np.round((u / (W - 1) + 1) / 2 * 65535)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), bgr)


def write_moving_patch(var, frames: int = 3) -> None:
    """A wall 10 m ahead; the camera slides +0.5 m in x per frame; a patch on it moves +0.3 m per frame.

    Static flow is -fx * 0.5 / 10 = -1.5 px, the patch's -1.5 + fx * 0.3 / 10 = -0.6 px; the backward
    flow of frame k+1 is the opposite, except in rows 0-1, where it is wrong (as at an occlusion).
    """
    rows_k, rows_e = [INTR_HEADER], [EXTR_HEADER]
    patch = np.zeros((H, W), bool)
    patch[12:16, 10:18] = True
    for f in range(frames):
        for d in ("rgb", "depth"):
            (var / "frames" / d / "Camera_0").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(var / "frames" / "rgb" / "Camera_0" / f"rgb_{f:05d}.jpg"), np.full((H, W, 3), 99, np.uint8))
        cv2.imwrite(str(var / "frames" / "depth" / "Camera_0" / f"depth_{f:05d}.png"), np.full((H, W), 1000, np.uint16))
        E = np.eye(4)
        E[0, 3] = -0.5 * f
        rows_k.append(f"{f} 0 {FX} {FY} {CX} {CY}")
        rows_e.append(f"{f} 0 " + " ".join(f"{v:.10g}" for v in E.reshape(-1)))
        u = np.where(patch, -0.6, -1.5)
        ones = np.ones((H, W), np.uint16)
        if f < frames - 1:
            _flow_png(var / "frames" / "forwardFlow" / "Camera_0" / f"flow_{f:05d}.png", u, 0 * u, ones)
        if f > 0:
            back = np.where(np.roll(patch, -1, axis=1), 0.6, 1.5)  # the patch has moved 0.6 px left
            back[:2] = 5.0
            _flow_png(var / "frames" / "backwardFlow" / "Camera_0" / f"backwardFlow_{f:05d}.png", back, 0 * u, ones)
    (var / "intrinsic.txt").write_text("\n".join(rows_k) + "\n")
    (var / "extrinsic.txt").write_text("\n".join(rows_e) + "\n")


def test_flow_lifts_to_two_frame_tracks_of_the_moving_patch(tmp_path):
    write_moving_patch(tmp_path / "Scene06" / "rain")
    ds = VKITTI2Dataset(str(tmp_path), tracks_per_pair=10_000)
    clip = ds.load_frames(0, torch.arange(3))
    assert clip.tracks_3d.shape == (3, 2 * (H - 2) * (W - 1), 3)  # 2 pairs; rows 0-1 occluded, column 0 leaves
    for a in (0, 1):
        both = clip.track_valid[a] & clip.track_valid[a + 1]
        assert both.sum() == (H - 2) * (W - 1) and not clip.track_valid[2 - 2 * a][both].any()
        src = clip.tracks_2d[a][both]
        assert (src[:, 1] >= 2).all()  # the bad backward flow rejected rows 0-1
        moved = clip.tracks_3d[a + 1][both] - clip.tracks_3d[a][both]
        in_patch = (src[:, 1] >= 12) & (src[:, 1] < 16) & (src[:, 0] >= 10) & (src[:, 0] < 18)
        expect = torch.where(in_patch, 0.3, 0.0)
        assert torch.allclose(moved[:, 0], expect, atol=2e-3) and moved[:, 1:].abs().max() < 2e-3
        assert torch.allclose(clip.tracks_3d[a][both][:, 2], torch.tensor(10.0))  # the wall, world z
    s = VKITTI2Dataset(str(tmp_path), num_views=3, num_queries=256, max_side=None, multiple=1, normalize=False)[0]
    validate_sample(s)
    cross = s["query_valid"] & (s["query_s"] != s["query_t"])
    assert cross.any() and ((s["query_s"] - s["query_t"]).abs()[cross] == 1).all()
    assert s["dynamic"].any() and torch.allclose(s["flow"][s["dynamic"]].norm(dim=-1), torch.tensor(0.3), atol=2e-3)


def test_without_flow_files_a_clip_has_no_tracks(release):
    assert VKITTI2Dataset(str(release)).load_frames(0, torch.arange(3)).tracks_3d is None
