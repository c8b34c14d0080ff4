"""CameraHead: shapes, activations, refinement semantics, VGGT key layout, registry build; rebasing, FoV clamp."""

from __future__ import annotations

import math

import pytest
import torch

from uq4r.heads.camera import (
    FOV_MAX,
    FOV_MIN,
    CameraHead,
    activate_pose,
    encoding_to_matrices,
    rebase_to_first_view,
)
from uq4r.registry import HEADS


def small_head(**kw) -> CameraHead:
    return CameraHead(**{"dim_in": 32, "trunk_depth": 1, "num_heads": 2, **kw})


def test_shapes_and_iterations():
    head = small_head(num_iterations=3).eval()
    (x,) = head.example_inputs(batch_size=2)
    out = head(x)
    assert len(out) == 3 and all(o.shape == (2, 3, 9) for o in out)
    assert len(head(x, num_iterations=5)) == 5


def test_fov_relu_and_linear_translation():
    raw = torch.tensor([[-1.0, 2.0, -3.0, 0.1, -0.2, 0.3, -0.9, -0.5, 0.7]])
    act = activate_pose(raw, "linear", "linear", "relu")
    assert torch.equal(act[..., :7], raw[..., :7])
    assert torch.equal(act[..., 7:], torch.tensor([[0.0, 0.7]]))
    inv = activate_pose(raw, "inv_log", "linear", "exp")
    assert torch.allclose(inv[..., :3], torch.sign(raw[..., :3]) * torch.expm1(raw[..., :3].abs()))
    assert torch.allclose(inv[..., 7:], raw[..., 7:].exp())
    with pytest.raises(KeyError, match="fl_act"):
        activate_pose(raw, fl_act="softplus")


def test_running_sum_of_raw_deltas_is_fed_back():
    """Step k's raw encoding = step k-1's raw + delta computed from step k-1's raw (not activated)."""
    torch.manual_seed(0)
    head = small_head(fl_act="linear", num_iterations=3).eval()
    with torch.no_grad():
        for p in head.parameters():
            p.add_(0.2 * torch.randn_like(p))
        (x,) = head.example_inputs()
        outs = head(x)
        tokens = head.token_norm(x)

        def delta(enc):
            s, sc, g = head.poseLN_modulation(head.embed_pose(enc)).chunk(3, -1)
            return head.pose_branch(head.trunk_norm(head.trunk(g * (head.adaln_norm(tokens) * (1 + sc) + s) + tokens)))

        r0 = delta(head.empty_pose_tokens.expand(1, 3, -1))
        r1 = r0 + delta(r0)
        r2 = r1 + delta(r1)
    for o, r in zip(outs, (r0, r1, r2)):
        torch.testing.assert_close(o, r)
    # Refinement changes the prediction, and every step differs.
    assert not torch.allclose(outs[0], outs[1])


def test_trunk_attends_across_views():
    head = small_head().eval()
    x = torch.randn(1, 3, 32)
    y = x.clone()
    y[:, 2] = torch.randn(1, 32)  # a constant shift would vanish in the token norm
    with torch.no_grad():
        a, b = head(x)[-1], head(y)[-1]
    assert not torch.allclose(a[:, 0], b[:, 0]), "view 0 must see the other views"


def test_shape_errors():
    head = small_head()
    with pytest.raises(ValueError, match=r"\(B, T, 32\)"):
        head(torch.randn(2, 3, 16))
    with pytest.raises(ValueError, match="num_heads"):
        CameraHead(dim_in=30, num_heads=4)
    with pytest.raises(ValueError, match="pose encoding"):
        CameraHead(dim_in=32, num_heads=2, pose_encoding_type="relT_quaR_FoV")


def test_vggt_key_layout_and_filter():
    head = small_head()
    keys = set(head.state_dict())
    for k in (
        "empty_pose_tokens",
        "token_norm.weight",
        "trunk_norm.bias",
        "embed_pose.weight",
        "poseLN_modulation.1.weight",
        "pose_branch.fc1.weight",
        "pose_branch.fc2.bias",
        "trunk.0.attn.qkv.weight",
        "trunk.0.ls1.gamma",
        "trunk.0.mlp.fc2.weight",
    ):
        assert k in keys
    assert head.pose_branch.fc1.out_features == 16
    sd = {f"camera_head.{k}": v for k, v in head.state_dict().items()}
    sd["point_head.x"] = torch.zeros(1)
    assert set(CameraHead.checkpoint_filter_fn(sd)) == keys


def test_registry_build_and_backward():
    head = HEADS.build(HEADS.test_config("camera"))
    (x,) = head.example_inputs()
    x.requires_grad_(True)
    sum(o.square().sum() for o in head(x)).backward()
    assert x.grad is not None
    assert all(p.grad is not None for p in head.parameters() if p.requires_grad)


def _matrices(enc: torch.Tensor) -> torch.Tensor:
    """Encodings (B, T, 9) -> world-to-camera (B, T, 4, 4), written out here from the quaternion formula."""
    q = enc[..., 3:7] / enc[..., 3:7].norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    R = torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    E = torch.zeros(*enc.shape[:-1], 4, 4, dtype=enc.dtype)
    E[..., :3, :3], E[..., :3, 3], E[..., 3, 3] = R, enc[..., :3], 1.0
    return E


def test_rebase_makes_view_0_the_identity_and_keeps_relative_poses():
    torch.manual_seed(0)
    raw = torch.randn(2, 5, 9, dtype=torch.float64)
    out = rebase_to_first_view(raw)
    assert torch.equal(out[:, 0, :7], torch.tensor([0, 0, 0, 0, 0, 0, 1.0], dtype=torch.float64).expand(2, 7))
    assert torch.equal(out[..., 7:], raw[..., 7:])
    E, E2 = _matrices(raw), _matrices(out)
    want = E @ torch.linalg.inv(E[:, :1])  # E_i E_0^-1
    torch.testing.assert_close(E2, want, atol=1e-12, rtol=0)
    assert (out[..., 6] >= 0).all()
    with pytest.raises(ValueError, match=r"\(B, T, 9\)"):
        rebase_to_first_view(torch.zeros(5, 9))


def test_camera_loss_is_the_same_on_rebased_cameras():
    """The loss reads the rebased encodings: value and gradient equal those of the raw ones (relative poses only)."""
    from uq4r.losses.camera import camera_step_loss

    torch.manual_seed(1)
    raw = torch.randn(2, 4, 9, dtype=torch.float64, requires_grad=True)
    gt = torch.randn(2, 4, 9, dtype=torch.float64)
    gt_q = gt[..., 3:7] / gt[..., 3:7].norm(dim=-1, keepdim=True)
    a, _ = camera_step_loss(raw, gt[..., :3], gt_q, gt[..., 7:])
    (ga,) = torch.autograd.grad(a.sum(), raw)
    b, _ = camera_step_loss(rebase_to_first_view(raw), gt[..., :3], gt_q, gt[..., 7:])
    (gb,) = torch.autograd.grad(b.sum(), raw)
    torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
    torch.testing.assert_close(ga, gb, atol=1e-9, rtol=0)


def test_fov_clamp_keeps_intrinsics_finite():
    H, W = 28, 42
    enc = torch.zeros(1, 3, 9)
    enc[..., 6] = 1.0
    enc[0, :, 7:] = torch.tensor([[0.0, 0.0], [math.pi, 4.0], [0.5, 1.2]])
    _, K = encoding_to_matrices(enc, H, W)
    assert torch.isfinite(K).all() and (K[..., 0, 0] > 0).all()
    # bounds 1 deg and 170 deg, focal lengths written out: f = (side / 2) / tan(fov / 2)
    assert FOV_MIN == pytest.approx(math.pi / 180) and FOV_MAX == pytest.approx(170 * math.pi / 180)
    f_max_y, f_max_x = (H / 2) / math.tan(math.pi / 360), (W / 2) / math.tan(math.pi / 360)
    f_min_x = (W / 2) / math.tan(85 * math.pi / 180)
    assert K[0, 0, 1, 1].item() == pytest.approx(f_max_y, rel=1e-5) and K[0, 0, 0, 0].item() == pytest.approx(
        f_max_x, rel=1e-5
    )
    assert K[0, 1, 0, 0].item() == pytest.approx(f_min_x, rel=1e-5)
    assert K[0, 1, 1, 1].item() == pytest.approx((H / 2) / math.tan(85 * math.pi / 180), rel=1e-5)
    # inside the bounds nothing changes
    assert K[0, 2, 1, 1].item() == pytest.approx((H / 2) / math.tan(0.25), rel=1e-5)
    assert K[0, 2, 0, 0].item() == pytest.approx((W / 2) / math.tan(0.6), rel=1e-5)


def test_model_hands_out_view_0_as_identity():
    from uq4r.factory import create_model

    torch.manual_seed(0)
    model = create_model("uq4r_tiny").eval()
    with torch.no_grad():
        for p in model.camera_head.parameters():  # a head far from the identity at view 0
            p.add_(0.3 * torch.randn_like(p))
        enc = model.encode(torch.rand(1, 3, 3, 28, 42))
        raw = model.camera_head(enc.camera_tokens)
    assert not torch.allclose(raw[-1][:, 0, :3], torch.zeros(3), atol=1e-3)
    for cam in enc.cameras:
        assert torch.equal(cam[:, 0, :7], torch.tensor([[0, 0, 0, 0, 0, 0, 1.0]]))
    w2c, K = enc.camera_matrices()
    assert torch.equal(w2c[:, 0], torch.eye(4)[None]) and torch.isfinite(K).all()
    E = _matrices(raw[-1].double())
    torch.testing.assert_close(_matrices(enc.cameras[-1].double()), E @ torch.linalg.inv(E[:, :1]), atol=1e-5, rtol=0)
