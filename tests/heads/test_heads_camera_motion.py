"""camera_head.match_motion (the matcher's view-0 -> view-t field in the token or read out), fov_prior, motion_prior."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from uq4r.geometry.lie import constant_rate_fit, se3_log
from uq4r.heads.camera import CameraHead, MatchMotion, apply_pose_change, rebase_to_first_view


def _keys_shifted(h: int, w: int, shift: int) -> torch.Tensor:
    """(1, 2, h, w, c) unit keys: view 1 is view 0 moved ``shift`` cells to the right (orthonormal cells)."""
    c = h * w
    base = torch.eye(c).reshape(h, w, c)  # every cell its own one-hot key: an unambiguous match
    moved = torch.roll(base, shifts=shift, dims=1)  # content of column x appears at column x + shift
    return torch.stack([base, moved])[None]


def test_displacement_field_of_a_known_shift():
    h, w, shift = 4, 6, 1
    m = MatchMotion(dim_out=8, grid=max(h, w))
    m.mlp = nn.Identity()
    keys = _keys_shifted(h, w, shift)
    # grid (6, 6) pools a 4 x 6 field by adaptive average: rows repeat, columns map one to one
    out = m(keys, scale=200.0).reshape(1, 2, 3, 6, 6)
    dx = out[0, 1, 0]  # view 1, x displacement
    # a cell one column to the right moves 2 / w in normalized uv, except the wrapped last column
    assert torch.allclose(dx[:, :-1], torch.full_like(dx[:, :-1], 2.0 / w), atol=1e-4)
    assert torch.allclose(dx[:, -1], torch.full_like(dx[:, -1], -2.0 * (w - 1) / w), atol=1e-4)
    assert out[0, 1, 1].abs().max() < 1e-4  # no vertical motion
    assert out[0, 0, :2].abs().max() < 1e-4  # view 0 against itself: no motion
    assert torch.allclose(out[0, :, 2], torch.ones(2, 6, 6), atol=1e-4)  # peaked matches


def test_starts_as_the_plain_head_and_then_reads_the_motion():
    torch.manual_seed(0)
    head = CameraHead(dim_in=16, trunk_depth=1, num_heads=2, match_motion={"grid": 2, "hidden": 8})
    plain = CameraHead(dim_in=16, trunk_depth=1, num_heads=2)
    plain.load_state_dict({k: v for k, v in head.state_dict().items() if not k.startswith("match_motion.")})
    tok = torch.randn(1, 2, 16)
    keys = nn.functional.normalize(torch.randn(1, 2, 4, 4, 8), dim=-1)
    a, b = head(tok, match_keys=keys)[-1], plain(tok)[-1]
    assert torch.allclose(a, b)  # zero-initialized last layer
    nn.init.normal_(head.match_motion.mlp[-1].weight)
    c = head(tok, match_keys=keys)[-1]
    d = head(tok, match_keys=torch.roll(keys, 1, dims=3))[-1]
    assert (c - d).abs().max() > 1e-4  # the output depends on the correspondence


def test_needs_keys_and_a_matcher():
    head = CameraHead(dim_in=16, trunk_depth=1, num_heads=2, match_motion={"grid": 2})
    with pytest.raises(ValueError, match="match_motion"):
        head(torch.randn(1, 2, 16))
    from uq4r.config import load_config
    from uq4r.factory import create_model

    cfg = load_config(
        "quickstart",
        [
            "model.camera_head.match_motion={grid: 2}",
            "model.matcher=null",
            "model.heads.corr={name: mlp, out_channels: 2, activation: identity}",
        ],
    )
    with pytest.raises(ValueError, match="model.matcher"):
        create_model(cfg)


def test_window_keeps_the_match_near_its_cell():
    # view 1 is view 0 moved 3 cells right: the global match finds it, a window of 1 cell cannot, 3 cells can
    h, w = 4, 8
    keys = _keys_shifted(h, w, 3)

    def dx(window: int | None) -> torch.Tensor:
        m = MatchMotion(dim_out=8, grid=w, window=window, token=False, readout=True)
        return m.features(keys, 200.0).reshape(1, 2, 3, w, w)[0, 1, 0, :, :5]  # columns that do not wrap

    assert torch.allclose(dx(None), torch.full((w, 5), 6.0 / w), atol=1e-4)
    assert torch.allclose(dx(3), torch.full((w, 5), 6.0 / w), atol=1e-4)
    assert dx(1).abs().max() < 2.0 / w  # no match inside the window: at most its mean offset


def test_readout_regresses_the_pose_change_directly():
    torch.manual_seed(0)
    mm = {"grid": 2, "hidden": 8, "readout": True, "token": False}
    head = CameraHead(dim_in=16, trunk_depth=1, num_heads=2, match_motion=mm)
    plain = CameraHead(dim_in=16, trunk_depth=1, num_heads=2)
    plain.load_state_dict({k: v for k, v in head.state_dict().items() if not k.startswith("match_motion.")})
    tok = torch.randn(1, 2, 16)
    keys = nn.functional.normalize(torch.randn(1, 2, 4, 4, 8), dim=-1)
    assert torch.allclose(head(tok, match_keys=keys)[-1], plain(tok)[-1])  # zero-initialized readout
    assert head.match_motion is not None and head.match_motion.readout is not None
    with torch.no_grad():
        head.match_motion.readout.bias.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0, 0.05, 0.0]))
    outs, base = head(tok, match_keys=keys), plain(tok)
    for a, b in zip(outs, base):  # every refinement step: t + dt, q <- (dq, 1) q
        assert torch.allclose(a[..., :3], b[..., :3] + torch.tensor([0.1, -0.2, 0.3]), atol=1e-6)
        assert torch.allclose(a, apply_pose_change(b, torch.tensor([0.1, -0.2, 0.3, 0.0, 0.05, 0.0]).expand(1, 2, 6)))


def test_pose_change_composes_rotations():
    enc = torch.zeros(1, 1, 9)
    enc[..., 3:7] = torch.tensor([0.0, math.sin(0.1), 0.0, math.cos(0.1)])  # 0.2 rad about y
    out = apply_pose_change(enc, torch.tensor([0.0, 0.0, 0.0, 0.0, math.tan(0.05), 0.0]).reshape(1, 1, 6))
    q = out[..., 3:7] / out[..., 3:7].norm(dim=-1, keepdim=True)
    assert torch.allclose(q, torch.tensor([0.0, math.sin(0.15), 0.0, math.cos(0.15)]).reshape(1, 1, 4), atol=1e-6)
    assert torch.equal(apply_pose_change(enc, torch.zeros(1, 1, 6)), enc)
    with pytest.raises(ValueError, match="pose change"):
        apply_pose_change(enc, torch.zeros(1, 1, 7))


def test_detach_stops_the_camera_gradient_at_the_keys():
    for detach in (False, True):
        torch.manual_seed(0)
        head = CameraHead(
            dim_in=16, trunk_depth=1, num_heads=2, match_motion={"grid": 2, "readout": True, "detach": detach}
        )
        assert head.match_motion is not None and head.match_motion.readout is not None
        nn.init.normal_(head.match_motion.readout.weight)
        keys = nn.functional.normalize(torch.randn(1, 2, 4, 4, 8), dim=-1).requires_grad_()
        head(torch.randn(1, 2, 16), match_keys=keys)[-1].sum().backward()
        assert (keys.grad is None) == detach
        assert head.match_motion.readout.weight.grad is not None  # the readout itself still learns


def test_bad_match_motion_options():
    with pytest.raises(ValueError, match="nothing reads"):
        MatchMotion(dim_out=8, token=False, readout=False)
    with pytest.raises(ValueError, match="window"):
        MatchMotion(dim_out=8, window=-1)
    with pytest.raises(ValueError, match=r"pool must be one of \('mean', 'median'\)"):
        MatchMotion(dim_out=8, pool="max")


def _smooth_keys(zoom: float, h: int = 24, c: int = 16, seed: int = 0) -> torch.Tensor:
    """(1, 2, h, h, c) unit keys of a smooth random texture: view 1 is view 0 magnified by ``zoom`` about the centre."""
    g = torch.Generator().manual_seed(seed)
    tex = torch.randn(1, c, 8 * h, 8 * h, generator=g)
    for _ in range(2):
        tex = nn.functional.avg_pool2d(tex, 9, 1, 4)

    def view(z: float) -> torch.Tensor:
        lin = torch.linspace(-1, 1, h) / z
        yy, xx = torch.meshgrid(lin, lin, indexing="ij")
        grid = 0.5 * torch.stack([xx, yy], -1)[None]  # the inner half of the texture: no padding at the border
        return nn.functional.grid_sample(tex, grid, align_corners=True)[0].permute(1, 2, 0)

    return nn.functional.normalize(torch.stack([view(1.0), view(zoom)])[None], dim=-1)


def _radial(m: MatchMotion, keys: torch.Tensor) -> float:
    """Mean radial component of view 1's field, per cell (m.grid = the key grid)."""
    from uq4r.decoders.position import token_centres

    h = keys.shape[2]
    disp = m.features(keys, 30.0).reshape(1, 2, 3, h * h)[0, 1, :2].T
    return float((disp * token_centres(h, h)).sum(-1).mean())


def test_symmetric_field_cancels_the_borders_pull_inwards():
    """The window, cut at the border, pulls a diffuse soft-argmax to the centre: an expansion then reads smaller
    and a contraction larger. The field averaged with view 1 matched back, negated, reads both alike."""
    kw = {"dim_out": 8, "grid": 24, "window": 4, "token": False, "readout": True}
    plain, sym = MatchMotion(**kw), MatchMotion(**kw, symmetric=True)
    expand, contract = _smooth_keys(1.03), _smooth_keys(1 / 1.03)
    p_out, p_in = _radial(plain, expand), _radial(plain, contract)
    s_out, s_in = _radial(sym, expand), _radial(sym, contract)
    assert p_out > 0 > p_in and s_out > 0 > s_in
    assert abs(p_out + p_in) > 0.1 * abs(p_in)  # lopsided: the pull inwards adds to a contraction
    assert abs(s_out + s_in) < 0.5 * abs(p_out + p_in)
    assert _radial(sym, _smooth_keys(1.0)) == pytest.approx(0.0, abs=1e-6)


def test_median_pool_ignores_an_object_over_a_minority_of_a_region():
    """View 1 is view 0 moved one cell right, except a 'moving object' over 2 of each 4 x 4 region's 16 cells that
    matches 3 cells left: the mean pools the object in, the median the camera's shift."""
    h, w = 8, 8
    keys = _keys_shifted(h, w, 1)
    c = keys.shape[-1]
    moved = keys[0, 1].clone()
    obj = [(r, x) for r in range(0, h, 4) for x in (4, 5)]  # 2 cells per region (the right-hand regions)
    base = torch.eye(c).reshape(h, w, c)
    for r, x in obj:  # cell (r, x) of view 0 is seen 3 cells left in view 1, not 1 right
        moved[r, x - 3 + 0] = base[r, x]
        moved[r, (x + 1) % w] = 0.0
    keys = torch.stack([keys[0, 0], nn.functional.normalize(moved + 1e-6, dim=-1)])[None]

    def dx(pool: str) -> torch.Tensor:
        m = MatchMotion(dim_out=8, grid=2, window=4, token=False, readout=True, pool=pool)
        return m.features(keys, 200.0).reshape(1, 2, 3, 2, 2)[0, 1, 0]

    # the right-hand regions (columns 4..7) without the wrapped last column in play: the median holds 2 / w
    assert torch.allclose(dx("median")[:, 1], torch.full((2,), 2.0 / w), atol=1e-3)
    assert (dx("mean")[:, 1] - 2.0 / w).abs().min() > 0.05
    assert torch.allclose(dx("median")[:, 0], torch.full((2,), 2.0 / w), atol=1e-3)


def test_fov_prior_is_a_bounded_residual():
    head = CameraHead(dim_in=16, trunk_depth=1, num_heads=2, fov_prior=[60.0, 30.0])
    with torch.no_grad():
        head.pose_branch.fc2.bias[7:].fill_(1e4)  # a raw FoV far past any relu / exp range
        hi = head(torch.randn(1, 2, 16))[-1][..., 7:]
        head.pose_branch.fc2.weight.zero_()
        head.pose_branch.fc2.bias.zero_()
        mid = head(torch.randn(1, 2, 16))[-1][..., 7:]
    assert torch.allclose(hi, torch.full_like(hi, math.radians(90.0)))
    assert torch.allclose(mid, torch.full_like(mid, math.radians(60.0)))  # the prior at a zero raw FoV
    for bad in ([60.0], [20.0, 30.0], [170.0, 20.0]):
        with pytest.raises(ValueError, match="fov_prior"):
            CameraHead(dim_in=16, trunk_depth=1, num_heads=2, fov_prior=bad)


def test_constant_velocity_prior_outputs_one_rate_per_clip_read_from_the_input():
    torch.manual_seed(0)
    head = CameraHead(dim_in=16, trunk_depth=1, num_heads=2, motion_prior="constant_velocity")
    plain = CameraHead(dim_in=16, trunk_depth=1, num_heads=2)
    plain.load_state_dict(head.state_dict())
    with torch.no_grad():
        head.pose_branch.fc2.weight.normal_(0, 0.5)  # poses far from the identity, different per view
        plain.pose_branch.fc2.weight.copy_(head.pose_branch.fc2.weight)
    tok = torch.randn(2, 5, 16, requires_grad=True)
    outs = head(tok)
    raw = rebase_to_first_view(plain(tok)[-1])
    for enc in outs:
        assert torch.allclose(enc[:, 0, :7], torch.tensor([0.0] * 6 + [1.0]), atol=1e-6)  # view 0: identity
        omega, rho = se3_log(enc[..., 3:7], enc[..., :3])
        k = torch.arange(5.0)[None, :, None]
        # every view's twist is k times view 1's: one constant rate per clip
        assert torch.allclose(omega, k * omega[:, 1:2], atol=1e-5) and torch.allclose(rho, k * rho[:, 1:2], atol=1e-5)
    q_fit, t_fit = constant_rate_fit(raw[..., 3:7], raw[..., :3])
    assert torch.allclose(outs[-1][..., :3], t_fit, atol=1e-5) and torch.allclose(outs[-1][..., 3:7], q_fit, atol=1e-5)
    assert torch.allclose(outs[-1][..., 7:], raw[..., 7:])  # the FoV of each view is kept
    assert (outs[-1][0, 1:] - outs[-1][1, 1:]).abs().max() > 1e-3  # the rate differs between clips
    outs[-1][..., :7].sum().backward()
    assert torch.isfinite(tok.grad).all() and tok.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="motion_prior"):
        CameraHead(dim_in=16, trunk_depth=1, num_heads=2, motion_prior="constant_acceleration")
