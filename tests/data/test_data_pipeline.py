"""Training pipeline pieces: frame sampling, resizing, video reading, augmentation, collate, mixture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from uq4r.data.augment import ClipAugment
from uq4r.data.collate import collate_samples
from uq4r.data.format_writers import synthetic_raw_clip, write_png
from uq4r.data.mixture import PAPER_MIXTURE, MixtureDataset
from uq4r.data.sample import validate_sample
from uq4r.data.sampler import clip_to_sample, resize_clip, sample_clip_frames
from uq4r.data.synthetic import SyntheticDataset
from uq4r.data.video import read_frames, resize_frames, target_size
from uq4r.registry import DATASETS


def test_clip_frames_sorted_lengths_and_strides():
    g = torch.Generator().manual_seed(0)
    lengths = set()
    for _ in range(50):
        f = sample_clip_frames(40, (4, 12), g, max_stride=3)
        lengths.add(len(f))
        assert (f.diff() > 0).all() and f.min() >= 0 and f.max() < 40 and 4 <= len(f) <= 12
    assert len(lengths) > 4
    assert len(sample_clip_frames(3, (4, 12), g)) == 3  # short sequences: all frames


def test_target_size_keeps_aspect_and_multiples():
    assert target_size(350, 434, 504) == (350, 434)  # no upscaling: only rounding... to multiples of 14
    assert target_size(1080, 1920, 504) == (280, 504)
    h, w = target_size(436, 1024, 504)
    assert h % 14 == 0 and w % 14 == 0 and w == 504 and abs(h / w - 436 / 1024) < 14 / w
    with pytest.raises(ValueError, match="positive"):
        target_size(0, 5)


def test_resize_clip_keeps_normalized_geometry():
    clip = synthetic_raw_clip(seed=1, num_views=3, height=40, width=60, num_tracks=30)
    small = resize_clip(clip, max_side=28)
    assert small.images.shape[-2:] == (14, 28) and small.depth.shape[-2:] == (14, 28)
    g = torch.Generator().manual_seed(0)
    a = clip_to_sample(clip, 100, g, normalize=False)
    b = clip_to_sample(small, 100, torch.Generator().manual_seed(0), normalize=False)
    # same tracks chosen; normalized uv agree up to the anisotropic rounding of the new size
    m = a["query_valid"] & b["query_valid"]
    assert torch.allclose(a["target_point"][m], b["target_point"][m])
    assert (a["query_uv"][m] - b["query_uv"][m]).abs().max() < 0.08


def test_resize_clip_to_an_exact_size_moves_the_principal_point_with_pixel_centres():
    clip = synthetic_raw_clip(seed=1, num_views=2, height=40, width=60, num_tracks=8)
    out = resize_clip(clip, size=(20, 45))  # aspect not kept: sx = 0.75, sy = 0.5
    assert out.images.shape[-2:] == (20, 45) and out.depth_valid.shape[-2:] == (20, 45)
    K, K2 = clip.intrinsics, out.intrinsics
    assert torch.allclose(K2[:, 0, 0], K[:, 0, 0] * 0.75) and torch.allclose(K2[:, 1, 1], K[:, 1, 1] * 0.5)
    assert torch.allclose(K2[:, 0, 2] + 0.5, (K[:, 0, 2] + 0.5) * 0.75)
    assert torch.equal(out.depth_valid, out.depth_valid & (out.depth > 0))  # nearest: no depth mixed with holes
    assert resize_clip(clip, size=(40, 60)) is clip
    with pytest.raises(ValueError, match="size must be positive"):
        resize_clip(clip, size=(0, 10))


def test_read_frames_folder_and_video(tmp_path):
    imgs = torch.rand(3, 3, 30, 44)
    for i in range(3):
        write_png(tmp_path / "f" / f"{i}.png", imgs[i])
    fr = read_frames(tmp_path / "f")
    assert fr.shape == (3, 3, 30, 44) and (fr - imgs).abs().max() <= 1 / 255 + 1e-6
    assert read_frames(tmp_path / "f", max_side=28).shape[-2:] == (14, 28)
    vw = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5, (44, 30))
    for i in range(4):
        vw.write(np.full((30, 44, 3), 60 * i, np.uint8))
    vw.release()
    v = read_frames(tmp_path / "v.avi", stride=2)
    assert v.shape == (2, 3, 30, 44) and abs(float(v[1].mean()) - 120 / 255) < 0.03
    with pytest.raises(OSError, match="no such"):
        read_frames(tmp_path / "missing.mp4")
    assert resize_frames(fr, 504, 14).shape[-2:] == (28, 42)


def test_augment_changes_colours_not_geometry_and_is_seeded():
    s = SyntheticDataset(num_clips=1, num_views=3, height=28, width=28, num_queries=8)[0]
    aug = ClipAugment(jitter_p=1.0, blur_p=1.0, jpeg_p=1.0)
    a, b = aug(s["images"], seed=3), aug(s["images"], seed=3)
    assert torch.equal(a, b) and a.shape == s["images"].shape
    assert (a - s["images"]).abs().mean() > 0.01 and a.min() >= 0 and a.max() <= 1
    ds = SyntheticDataset(num_clips=1, num_views=3, height=28, width=28, num_queries=8, augment=True)
    t = ds[0]
    validate_sample(t)
    assert torch.equal(t["target_uv"], s["target_uv"])  # no flips: supervision unchanged


def test_collate_pads_views_and_queries():
    a = SyntheticDataset(num_clips=1, num_views=2, height=14, width=14, num_queries=10)[0]
    b = SyntheticDataset(num_clips=1, num_views=4, height=14, width=14, num_queries=7, seed=9)[0]
    batch = collate_samples([a, b])
    assert batch["images"].shape == (2, 4, 3, 14, 14) and batch["query_uv"].shape == (2, 10, 2)
    assert batch["view_mask"].tolist() == [[True, True, False, False], [True] * 4]
    assert batch["query_mask"][1].sum() == 7 and not batch["query_valid"][1, 7:].any()
    assert torch.equal(batch["extrinsics"][0, 3], a["extrinsics"][1])  # padding repeats the last view
    assert batch["dataset"] == ["synthetic", "synthetic"] and batch["scale"].shape == (2,)
    c = SyntheticDataset(num_clips=1, num_views=2, height=28, width=14, num_queries=3)[0]
    with pytest.raises(ValueError, match="H x W"):
        collate_samples([a, c])


def test_mixture_follows_weights_and_is_deterministic():
    mix = DATASETS.build(DATASETS.test_config("mixture"))
    validate_sample(mix[0])
    m = MixtureDataset(
        [
            SyntheticDataset(num_clips=3, num_views=1, height=14, width=14, num_queries=2),
            SyntheticDataset(num_clips=3, num_views=1, height=14, width=14, num_queries=2),
        ],
        weights=[3.0, 1.0],
        num_samples=2000,
    )
    picks = torch.tensor([m.locate(i)[0] for i in range(2000)])
    assert abs(float((picks == 0).float().mean()) - 0.75) < 0.04
    assert m.locate(5) == m.locate(5)
    assert PAPER_MIXTURE["pointodyssey"] == 0.4 and abs(PAPER_MIXTURE["stereo4d"] - 1 / 15) < 1e-9
    with pytest.raises(ValueError, match="weights"):
        MixtureDataset([SyntheticDataset(num_clips=1)], weights=[1.0, 2.0])
