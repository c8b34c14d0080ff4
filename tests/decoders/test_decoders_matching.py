"""GlobalMatch: the soft-argmax finds a planted match, gathers the query's own view, and starts as identity on q_c."""

from __future__ import annotations

import pytest
import torch

from uq4r.decoders.matching import GlobalMatch
from uq4r.decoders.position import token_centres


def _planted(
    H: int = 8, W: int = 8, C: int = 16, T: int = 3
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A level whose view t holds, at pixel (2, 5), the feature of view 0 at pixel (6, 1); other pixels noise."""
    g = torch.Generator().manual_seed(0)
    vol = torch.randn(1, C, T, H, W, generator=g)
    vol[0, :, 2, 2, 5] = vol[0, :, 0, 6, 1] * 3
    centres = token_centres(H, W).reshape(H, W, 2)
    uv = centres[6, 1].reshape(1, 1, 2)
    return [vol], uv, torch.zeros(1, 1, dtype=torch.long), torch.full((1, 1), 2, dtype=torch.long), centres[2, 5]


def test_soft_argmax_lands_on_the_planted_match_of_the_query_view() -> None:
    pyr, uv, s, t, want = _planted()
    m = GlobalMatch(dim=8, level_dims=(16,), level=0, match_dim=16, init_scale=200.0)
    with torch.no_grad():
        m.key[1].weight.copy_(torch.eye(16))  # identity embedding: matching is the raw cosine
        m.key[1].bias.zero_()
    _, match = m(torch.zeros(1, 1, 8), pyr, uv, s, t)
    torch.testing.assert_close(match["uv"][0, 0], want, atol=0.02, rtol=0)
    assert match["logits"].shape == match["cells"].shape == (1, 1, 64)
    assert int(match["cells"][0, 0, match["logits"][0, 0].argmax()]) == 2 * 8 + 5
    assert match["size"].tolist() == [8, 8]
    _, other = m(torch.zeros(1, 1, 8), pyr, uv, s, torch.ones_like(t))  # view 1 holds no planted copy
    assert (other["uv"][0, 0] - want).norm() > 0.1


def test_window_limits_the_search_around_the_source_pixel() -> None:
    pyr, uv, s, t, want = _planted()  # the planted match sits 4 rows and 4 columns away from the source pixel
    m = GlobalMatch(dim=8, level_dims=(16,), level=0, match_dim=16, init_scale=200.0, window=2)
    with torch.no_grad():
        m.key[1].weight.copy_(torch.eye(16))
        m.key[1].bias.zero_()
    _, match = m(torch.zeros(1, 1, 8), pyr, uv, s, t)
    assert match["logits"].shape == (1, 1, 5 * 5)  # only the window's cells are scored
    finite = torch.isfinite(match["logits"][0, 0])
    assert int(finite.sum()) == 4 * 4  # rows 4..7 x columns 0..3: +-2 around (6, 1), clipped at the border
    rows, cols = match["cells"][0, 0][finite] // 8, match["cells"][0, 0][finite] % 8
    assert set(rows.tolist()) == {4, 5, 6, 7} and set(cols.tolist()) == {0, 1, 2, 3}
    assert (match["cells"][0, 0][~finite] == -1).all()
    assert (match["uv"][0, 0] - uv[0, 0]).abs().max() <= 2 * 2 / 8 + 1e-6  # stays inside the window
    assert (match["uv"][0, 0] - want).norm() > 0.1


def test_starts_near_identity_and_gets_gradients() -> None:
    m = GlobalMatch(dim=8, level_dims=(16, 16), level=1, match_dim=8)
    q_c, pyr, uv, s, t = m.example_inputs()
    pyr = [p.requires_grad_() for p in pyr]
    out, match = m(q_c, pyr, uv, s, t)
    assert out.shape == q_c.shape and match["uv"].shape == uv.shape
    assert (out - q_c).abs().max() < 0.05
    (out.sum() + match["uv"].sum()).backward()
    assert pyr[1].grad is not None and pyr[1].grad.abs().sum() > 0
    assert all(p.grad is not None for p in m.parameters())


def test_bad_level_is_refused() -> None:
    with pytest.raises(ValueError, match="level"):
        GlobalMatch(dim=8, level_dims=(16, 16), level=2)


def test_backbone_grad_scales_only_the_gradient_into_the_features() -> None:
    full = GlobalMatch(dim=8, level_dims=(16, 16), level=1, match_dim=8)
    part = GlobalMatch(dim=8, level_dims=(16, 16), level=1, match_dim=8, backbone_grad=0.25)
    part.load_state_dict(full.state_dict())
    q_c, pyr, uv, s, t = full.example_inputs()
    grads = []
    for m in (full, part):
        level = pyr[1].clone().requires_grad_()
        out, match = m(q_c, [pyr[0], level], uv, s, t)
        (out.sum() + match["uv"].sum()).backward()
        grads.append((out.detach(), level.grad))
    torch.testing.assert_close(grads[1][0], grads[0][0])  # the same forward
    torch.testing.assert_close(grads[1][1], 0.25 * grads[0][1])
    with pytest.raises(ValueError, match="backbone_grad"):
        GlobalMatch(dim=8, level_dims=(16,), level=0, backbone_grad=1.5)


def test_window_gather_equals_the_masked_full_search() -> None:
    """The gathered window scores exactly the cells a full search masked to the same window would."""
    torch.manual_seed(0)
    full = GlobalMatch(dim=8, level_dims=(16, 16), level=1, match_dim=8)
    win = GlobalMatch(dim=8, level_dims=(16, 16), level=1, match_dim=8, window=1)
    win.load_state_dict(full.state_dict())
    pyr = [torch.randn(2, 16, 3, 7, 9) for _ in range(2)]
    uv = torch.rand(2, 11, 2) * 2.2 - 1.1  # some queries off the image: their window is clamped
    s = torch.randint(0, 3, (2, 11))
    t = torch.randint(0, 3, (2, 11))
    _, a = full(torch.zeros(2, 11, 8), pyr, uv, s, t)
    _, b = win(torch.zeros(2, 11, 8), pyr, uv, s, t)
    cells, inside = win.window_cells(uv, 7, 9)
    want = a["logits"].gather(-1, cells).masked_fill(~inside, float("-inf"))
    torch.testing.assert_close(b["logits"], want)
    p = want.softmax(-1)
    centres = token_centres(7, 9)
    torch.testing.assert_close(b["uv"], (p[..., None] * centres[cells]).sum(-2))


def test_own_features_come_from_the_images_and_train_only_the_matcher() -> None:
    torch.manual_seed(0)
    m = GlobalMatch(dim=8, level_dims=(16, 16), level=1, match_dim=8, window=1, own_features=8, backbone_grad=0.0)
    q_c, pyr, uv, s, t = m.example_inputs()
    images = torch.rand(1, 2, 3, 24, 24)  # stride 4 -> 6 x 6, the level's size
    level = pyr[1].clone().requires_grad_()
    targets = m.embed_targets([pyr[0], level], images)
    assert targets["volume"].shape == (1, 16 + 8, 2, 6, 6)
    out, match = m(q_c, [pyr[0], level], uv, s, t, targets)
    again, _ = m(q_c, [pyr[0], level], uv, s, t, images=images)  # called alone: encodes the images itself
    torch.testing.assert_close(out, again)
    (out.sum() + match["uv"].sum()).backward()
    assert level.grad is None or level.grad.abs().sum() == 0  # the backbone level is read, not trained
    assert m.encoder is not None and m.encoder.net[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="needs the images"):
        m(q_c, pyr, uv, s, t)
    with pytest.raises(ValueError, match="own_features"):
        GlobalMatch(dim=8, level_dims=(16,), level=0, own_features=-1)
