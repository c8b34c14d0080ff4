"""CameraHead: shapes, activations, refinement semantics, VGGT key layout, registry build."""

from __future__ import annotations

import pytest
import torch

from uq4r.heads.camera import CameraHead, activate_pose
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
