"""Camera loss options: the Huber component error (robust / huber_delta) and the pixel-space part (pixel_weight)."""

from __future__ import annotations

import math

import pytest
import torch

from uq4r.losses.camera import CameraLoss, PixelTargets, camera_step_loss, component_error


def test_huber_values_by_hand():
    d = torch.tensor([0.0, 0.02, -0.02, 0.05, 0.2, -1.0])
    # delta 0.05: d^2 / 0.1 inside, |d| - 0.025 outside
    want = torch.tensor([0.0, 0.004, 0.004, 0.025, 0.175, 0.975])
    assert torch.allclose(component_error(d, "huber", 0.05), want, atol=1e-7)
    assert torch.allclose(component_error(d, "l1"), d.abs())


def _encoding(t: list[list[float]], yaw_deg: list[float], fov: float = 1.0) -> torch.Tensor:
    """(1, T, 9) encodings of cameras rotated about y by yaw_deg with translations t."""
    h = torch.tensor([math.radians(a) / 2 for a in yaw_deg])
    q = torch.stack([torch.zeros_like(h), torch.sin(h), torch.zeros_like(h), torch.cos(h)], -1)
    return torch.cat([torch.tensor(t), q, torch.full((len(yaw_deg), 2), fov)], -1)[None]


def test_step_loss_huber_on_a_two_view_clip():
    # ground truth: view 1 moved 0.03 along x, no rotation; prediction: no motion, FoV off by 0.3
    gt = _encoding([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0]], [0.0, 0.0])
    pred = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 0.0], fov=1.3)
    loss, parts = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], (1.0, 10.0, 0.5), "huber", 0.05)
    # both ordered pairs miss 0.03 in one of 3 components: 0.03^2 / 0.1 / 3
    assert parts["translation"].item() == pytest.approx(0.009 / 3, rel=1e-5)
    assert parts["rotation"].item() == pytest.approx(0.0, abs=1e-7)
    assert parts["fov"].item() == pytest.approx(0.3 - 0.025, rel=1e-5)
    assert loss.item() == pytest.approx(0.003 + 0.5 * 0.275, rel=1e-5)
    _, l1 = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:])
    assert l1["translation"].item() == pytest.approx(0.01, rel=1e-5)


def test_huber_rotation_of_a_pan():
    # 2 degrees of yaw between the views, predicted as none: |q_y| = sin(1 deg) in one of 4 components
    gt = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 2.0])
    pred = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 0.0])
    _, parts = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], robust="huber", huber_delta=0.05)
    s = math.sin(math.radians(1.0))
    w = 1.0 - math.cos(math.radians(1.0))  # the w component differs too
    assert parts["rotation"].item() == pytest.approx((s * s + w * w) / 0.1 / 4, rel=1e-4)


def test_bad_options_fail_at_build():
    with pytest.raises(ValueError, match="robust"):
        CameraLoss(robust="l2")
    with pytest.raises(ValueError, match="huber_delta"):
        CameraLoss(robust="huber", huber_delta=0.0)
    with pytest.raises(ValueError, match="pixel_weight"):
        CameraLoss(pixel_weight=-1.0)
    with pytest.raises(ValueError, match="pixel_delta"):
        CameraLoss(pixel_weight=1.0, pixel_delta=0.0)


def _pixels(depth: float = 2.0, f: float = 50.0, T: int = 2, H: int = 16, W: int = 16) -> PixelTargets:
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]).expand(1, T, 3, 3)
    return PixelTargets(torch.full((1, T, H, W), depth), torch.ones(1, T, H, W, dtype=torch.bool), K, 4, 2.0)


def test_pixel_part_of_a_sideways_step_by_hand():
    # view 1 moved 0.1 along x at depth 2, f = 50: every pixel moves f * 0.1 / 2 = 2.5 px in u, 0 in v.
    # Predicted as no motion: Huber(2.5, delta 2) = 1.5 for u, 0 for v, mean 0.75, both ordered pairs
    gt = _encoding([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [0.0, 0.0])
    pred = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 0.0])
    px = _pixels()
    loss, parts = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], pixels=px, pixel_weight=2.0)
    assert parts["pixels"].item() == pytest.approx(0.75, rel=1e-5)
    assert loss.item() == pytest.approx(parts["translation"].item() + 2.0 * 0.75, rel=1e-5)
    _, exact = camera_step_loss(gt, gt[..., :3], gt[..., 3:7], gt[..., 7:], pixels=px, pixel_weight=2.0)
    assert exact["pixels"].item() == pytest.approx(0.0, abs=1e-6)
    _, off = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], pixels=px, pixel_weight=0.0)
    assert "pixels" not in off  # off by default: the paper's loss


def test_pixel_part_weights_translation_by_depth():
    # the same step seen on a wall twice as far moves every pixel half as far
    gt = _encoding([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [0.0, 0.0])
    pred = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 0.0])
    near = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], pixels=_pixels(1.0), pixel_weight=1.0)[1]
    far = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], pixels=_pixels(4.0), pixel_weight=1.0)[1]
    # 5 px (Huber 4) near, 1.25 px (Huber 0.390625) far, v unmoved: halves of those
    assert near["pixels"].item() == pytest.approx(2.0, rel=1e-5)
    assert far["pixels"].item() == pytest.approx(0.390625 / 2, rel=1e-5)


def test_pixel_part_needs_depth_in_the_batch():
    term = CameraLoss(pixel_weight=1.0)
    assert "depth" in term.requires_batch and "depth" not in CameraLoss().requires_batch

    class Enc:
        cameras = [_encoding([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [0.0, 0.0])]
        image_size = (16, 16)

    ext = torch.eye(4).expand(1, 2, 4, 4)
    batch = {"extrinsics": ext, "intrinsics": _pixels().K, "images": torch.zeros(1, 2, 3, 16, 16)}
    with pytest.raises(KeyError, match="depth"):
        term.compute(None, Enc(), batch)
    px = _pixels()
    value = term.compute(None, Enc(), {**batch, "depth": px.depth, "depth_valid": px.valid})
    assert value.logs["pixels_last"].item() == pytest.approx(0.75, rel=1e-5)


def test_direction_part_is_scale_free_and_skips_cameras_that_do_not_move():
    gt = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.03]], [0.0, 0.0])  # a dolly step of 0.03

    def direction(t1: list[float], truth: torch.Tensor = gt) -> float:
        pred = _encoding([[0.0, 0.0, 0.0], t1], [0.0, 0.0])
        args = (truth[..., :3], truth[..., 3:7], truth[..., 7:])
        _, parts = camera_step_loss(pred, *args, robust="huber", direction_weight=1.0, direction_eps=1e-4)
        return parts["direction"].item()

    assert direction([0.0, 0.0, 0.3]) == pytest.approx(0.0, abs=1e-4)  # right direction, 10x too long
    assert direction([0.0, 0.0, 0.003]) == pytest.approx(0.0, abs=1e-3)  # right direction, 10x too short
    assert direction([0.0, 0.0, -0.03]) == pytest.approx(2.0, abs=1e-4)  # backwards
    assert direction([0.03, 0.0, 0.0]) == pytest.approx(1.0, abs=1e-4)  # sideways
    pan = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 2.0])
    assert direction([0.03, 0.0, 0.0], pan) == 0.0  # no true translation: no direction to score
    # the eps-softened length keeps the gradient of a zero prediction finite
    pred = _encoding([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 0.0]).requires_grad_(True)
    loss, _ = camera_step_loss(pred, gt[..., :3], gt[..., 3:7], gt[..., 7:], direction_weight=1.0)
    loss.sum().backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[0, 1, 2] < 0  # pushes view 1 forward along +z
    with pytest.raises(ValueError, match="direction_weight"):
        CameraLoss(direction_weight=-1.0)
