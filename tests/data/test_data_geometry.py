"""Pin the camera conventions on real data nobody here made (../shared/data/room).

Warping a view into another with the ground-truth depth and poses, through our folder reader
and our unprojection / projection, must make the images agree far better than with a wrong
convention (inverted pose, OpenGL axes, transposed rotation). The renders have view-dependent
shading, so agreement is measured by normalized cross-correlation (gain/offset invariant).
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from uq4r.data.folder import FolderDataset
from uq4r.data.sample import validate_sample
from uq4r.data.sampler import clip_to_sample, resize_clip
from uq4r.geometry import invert_extrinsics, project, transform_points, unproject_depth

PAIRS = [(0, 1), (1, 0), (1, 2), (2, 1)]  # the room's views with large overlap


@pytest.fixture(scope="module")
def room(shared_dir):
    root = shared_dir / "data" / "room"
    if not root.is_dir():
        pytest.skip(f"{root} not found")
    ds = FolderDataset(str(root))
    return ds.load_frames(0, torch.arange(3))


@pytest.fixture(scope="module")
def small_room(room):
    return resize_clip(room, max_side=224)  # also exercises the intrinsics update of resizing


def _ncc(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()).clamp_min(1e-12))


def _warp_ncc(clip, E, i, j):
    _, _, H, W = clip.images.shape
    pts = unproject_depth(clip.depth[i], clip.intrinsics[i]).reshape(-1, 3)
    X = transform_points(invert_extrinsics(E[i]), pts)  # camera i -> world
    uv, z = project(transform_points(E[j], X), clip.intrinsics[j], H, W)
    warped = F.grid_sample(clip.images[j : j + 1], uv.reshape(1, H, W, 2), align_corners=False)[0].mean(0)
    m = clip.depth_valid[i] & (uv.abs() <= 1).all(-1).reshape(H, W) & (z.reshape(H, W) > 0)
    if m.sum() < 500:  # a wrong convention can leave almost no overlap: that is a failure too
        return -1.0
    return _ncc(clip.images[i].mean(0)[m], warped[m])


def test_room_reader_conventions(room):
    assert room.images.shape == (3, 3, 350, 434)
    assert torch.allclose(room.intrinsics[0, :2, 2], torch.tensor([216.5, 174.5]))  # (W-1)/2, (H-1)/2
    assert room.depth_valid.float().mean() > 0.9


def test_warp_with_our_conventions_beats_wrong_ones(small_room):
    room = small_room
    E = room.extrinsics  # world-to-camera (the reader inverted the file's camera-to-world poses)
    gl = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0])) @ E
    Rt = E.clone()
    Rt[:, :3, :3] = E[:, :3, :3].transpose(1, 2)
    for i, j in PAIRS:
        right = _warp_ncc(room, E, i, j)
        wrong = max(_warp_ncc(room, invert_extrinsics(E), i, j), _warp_ncc(room, gl, i, j), _warp_ncc(room, Rt, i, j))
        assert right > 0.8, (i, j, right)
        assert right > wrong + 0.15, (i, j, right, wrong)


def test_room_samples_reproject_consistently(small_room):
    s = clip_to_sample(small_room, 3000, torch.Generator().manual_seed(0), self_pair_fraction=0.0)
    validate_sample(s)
    H, W = s["images"].shape[-2:]
    assert (H, W) == (182, 224) and float(s["scale"]) > 0.5
    m = s["target_visible"] & (s["query_s"] != s["query_t"])
    assert m.sum() > 300 and (s["flow"] == 0).all()  # a static scene

    def colour(view, uv):
        return F.grid_sample(s["images"][view], uv[:, None, None], align_corners=False)[:, :, 0, 0].mean(-1)

    src, tgt = colour(s["query_s"][m], s["query_uv"][m]), colour(s["query_t"][m], s["target_uv"][m])
    shuffled = colour(s["query_t"][m], s["target_uv"][m].roll(97, 0))
    assert _ncc(src, tgt) > 0.7 and _ncc(src, tgt) > _ncc(src, shuffled) + 0.5
