import pytest
import torch

import uq4r
from uq4r.decoders.sampling import sample_views
from uq4r.geometry import pixel_to_normalized


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return uq4r.create_model("uq4r_tiny", chunk_size=64).eval()


@pytest.fixture(scope="module")
def clip():
    torch.manual_seed(1)
    return torch.rand(2, 3, 3, 42, 56)


@torch.no_grad()
def test_output_shapes_and_finiteness(model, clip):
    enc = model.encode(clip)
    Q = 37
    uv = torch.rand(2, Q, 2) * 2 - 1
    out = model.query(enc, uv, torch.randint(0, 3, (2, Q)), torch.randint(0, 3, (2, Q)))
    shapes = {
        "point": (2, Q, 3),
        "flow": (2, Q, 3),
        "corr": (2, Q, 2),
        "point_conf": (2, Q),
        "corr_conf": (2, Q, 4),
        "depth": (2, Q),
        "depth_conf": (2, Q),
    }
    for k, shp in shapes.items():
        v = getattr(out, k)
        assert tuple(v.shape) == shp, k
        assert torch.isfinite(v).all(), k
    assert (out.depth > 0).all() and (out.point_conf >= 1).all()
    assert len(enc.cameras) == 4 and enc.cameras[-1].shape == (2, 3, 9)
    w2c, K = enc.camera_matrices()
    assert w2c.shape == (2, 3, 4, 4) and K.shape == (2, 3, 3, 3)


@torch.no_grad()
def test_encode_is_query_independent_and_reusable(model, clip):
    enc = model.encode(clip)
    before = [p.clone() for p in enc.pyramid] + [enc.targets.clone()]
    uv = torch.rand(2, 20, 2) * 2 - 1
    s = torch.randint(0, 3, (2, 20))
    t = torch.randint(0, 3, (2, 20))
    mixed = model.query(enc, uv, s, t)
    after = [p for p in enc.pyramid] + [enc.targets]
    for a, b in zip(before, after):
        assert torch.equal(a, b)  # querying leaves the encoding untouched
    enc2 = model.encode(clip)
    torch.testing.assert_close(enc2.targets, enc.targets, rtol=0, atol=0)
    # one encoding answers each (s, t) selection; a mixed call equals per-pair calls
    for si in range(3):
        for ti in range(3):
            sel = (s == si) & (t == ti)
            if not sel.any():
                continue
            for b in range(2):
                idx = sel[b].nonzero().squeeze(1)
                if idx.numel() == 0:
                    continue
                one = model.query(model.encode(clip[b : b + 1]), uv[b : b + 1, idx], si, ti)
                torch.testing.assert_close(one.point, mixed.point[b : b + 1, idx], atol=1e-5, rtol=1e-5)
                torch.testing.assert_close(one.corr, mixed.corr[b : b + 1, idx], atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_chunked_equals_unchunked(model, clip):
    enc = model.encode(clip)
    uv = torch.rand(2, 300, 2) * 2 - 1
    s = torch.randint(0, 3, (2, 300))
    t = torch.randint(0, 3, (2, 300))
    a = model.query(enc, uv, s, t, chunk_size=100000)
    b = model.query(enc, uv, s, t, chunk_size=17)
    for (k, x), (_, y) in zip(a.items(), b.items()):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5, msg=k)


@torch.no_grad()
def test_tile_size_does_not_change_results(clip):
    """Cache tiles (per-query stages and the decoder's depth-first tiles) are invisible in the outputs."""
    torch.manual_seed(0)
    tiled = uq4r.create_model("uq4r_tiny", tile_size=23).eval()
    enc = tiled.encode(clip)
    uv = torch.rand(2, 300, 2) * 2 - 1
    s = torch.randint(0, 3, (2, 300))
    t = torch.randint(0, 3, (2, 300))
    a = tiled.query(enc, uv, s, t)
    tiled.tile_size = None
    b = tiled.query(enc, uv, s, t)
    for (k, x), (_, y) in zip(a.items(), b.items()):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5, msg=k)
    with pytest.raises(ValueError, match="tile_size"):
        uq4r.create_model("uq4r_tiny", tile_size=0)


@torch.no_grad()
def test_dense_equals_sparse_grid(model, clip):
    enc = model.encode(clip)
    dense = model.query_dense(enc, s=1, t=2, stride=3)
    H, W = clip.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(0, H, 3.0), torch.arange(0, W, 3.0), indexing="ij")
    uv = pixel_to_normalized(torch.stack([xs, ys], -1).reshape(-1, 2), H, W)[None].expand(2, -1, -1)
    sparse = model.query(enc, uv, 1, 2)
    assert dense.point.shape == (2, ys.shape[0], ys.shape[1], 3)
    torch.testing.assert_close(dense.point.reshape(2, -1, 3), sparse.point, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dense.depth.reshape(2, -1), sparse.depth, atol=1e-5, rtol=1e-5)


@torch.no_grad()
@pytest.mark.parametrize("T", [1, 2, 5, 13])
def test_any_clip_length_same_weights(model, T):
    images = torch.rand(1, T, 3, 28, 42)
    enc = model.encode(images)
    out = model.query(enc, torch.zeros(1, 5, 2), torch.zeros(1, 5, dtype=torch.long), torch.full((1, 5), T - 1))
    assert out.point.shape == (1, 5, 3) and torch.isfinite(out.point).all()
    assert enc.cameras[-1].shape == (1, T, 9)


@torch.no_grad()
def test_subpixel_queries_vary_continuously(model, clip):
    enc = model.encode(clip)
    H, W = clip.shape[-2:]
    px = 2.0 / W  # one pixel in normalized units
    u = torch.linspace(-0.3, -0.3 + px, 11)  # 0.1-pixel steps
    uv = torch.stack([u, torch.full_like(u, 0.1)], -1)[None].expand(2, -1, -1).contiguous()
    out = model.query(enc, uv, 0, 1)
    d = (out.point[:, 1:] - out.point[:, :-1]).norm(dim=-1)
    assert (d > 0).all(), "sub-pixel steps must change the output (no rounding)"
    # continuity: the change shrinks with the step (no jumps at pixel or token borders)
    base = uv[:, :1]
    changes = []
    for step in (0.1, 0.01, 0.001):
        moved = model.query(enc, base + torch.tensor([step * px, 0.0]), 0, 1).point
        changes.append((moved - out.point[:, :1]).norm(dim=-1).max().item())
    assert changes[0] > changes[1] > changes[2] > 0
    assert changes[2] < changes[0] / 20


def test_align_corners_false_convention():
    """Pixel centre x maps to (x + 0.5) / W * 2 - 1 and samples exactly that pixel's value."""
    B, T, H, W = 1, 3, 4, 6
    xs = torch.arange(W, dtype=torch.float32).view(1, 1, 1, 1, W).expand(B, 1, T, H, W)
    ys = torch.arange(H, dtype=torch.float32).view(1, 1, 1, H, 1).expand(B, 1, T, H, W)
    vol = torch.cat([xs, ys], dim=1) + 100 * torch.arange(T).view(1, 1, T, 1, 1)
    pix = torch.tensor([[0.0, 0.0], [5.0, 3.0], [2.0, 1.0], [2.5, 1.25]])
    uv = pixel_to_normalized(pix, H, W)[None]
    torch.testing.assert_close(uv[0, 0], torch.tensor([0.5 / 6 * 2 - 1, 0.5 / 4 * 2 - 1]))
    for view in range(T):
        got = sample_views(vol, uv, torch.full((1, 4), view))
        torch.testing.assert_close(got[0], pix + 100 * view, atol=1e-4, rtol=0)


@torch.no_grad()
def test_bad_inputs_raise_clear_errors(model, clip):
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        model.encode(torch.rand(3, 3, 28, 28))
    with pytest.raises(ValueError, match="multiples of the patch size"):
        model.encode(torch.rand(1, 2, 3, 30, 28))
    bad = torch.rand(1, 2, 3, 28, 28)
    bad[0, 1, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        model.encode(bad)
    enc = model.encode(clip)
    uv = torch.zeros(2, 4, 2)
    with pytest.raises(ValueError, match=r"s must lie in \[0, 3\)"):
        model.query(enc, uv, torch.full((2, 4), 3), 0)
    with pytest.raises(ValueError, match="t must lie in"):
        model.query(enc, uv, 0, torch.full((2, 4), -1))
    with pytest.raises(ValueError, match=r"uv must be \(B, Q, 2\)"):
        model.query(enc, torch.zeros(2, 4, 3), 0, 0)
    with pytest.raises(ValueError, match=r"uv must be \(B, Q, 2\) with B=2"):
        model.query(enc, torch.zeros(1, 4, 2), 0, 0)
    with pytest.raises(ValueError, match="integer view indices"):
        model.query(enc, uv, torch.zeros(2, 4), 0)
    with pytest.raises(ValueError, match="NaN"):
        model.query(enc, torch.full((2, 4, 2), float("inf")), 0, 0)


@torch.no_grad()
def test_empty_query_set_returns_empty_outputs(model, clip):
    enc = model.encode(clip)
    out = model.query(
        enc, torch.zeros(2, 0, 2), torch.zeros(2, 0, dtype=torch.long), torch.zeros(2, 0, dtype=torch.long)
    )
    assert out.point.shape == (2, 0, 3) and out.depth.shape == (2, 0) and out.corr_conf.shape == (2, 0, 4)


def test_parameter_counts():
    tiny = uq4r.create_model("uq4r_tiny")
    assert 1e5 < tiny.num_parameters() < 5e6


@torch.no_grad()
def test_head_selection_skips_decoder_for_source_heads(model, clip, monkeypatch):
    enc = model.encode(clip)
    uv = torch.rand(2, 30, 2) * 2 - 1
    full = model.query(enc, uv, 1, 2)
    calls = []
    monkeypatch.setattr(model.decoder, "forward", lambda *a, **k: calls.append(1))
    only = model.query(enc, uv, 1, 2, heads=["depth"])
    assert not calls, "depth reads q_s: the cross-attention decoder must not run"
    assert only.point is None and only.flow is None
    torch.testing.assert_close(only.depth, full.depth)
    with pytest.raises(KeyError, match="this model's heads"):
        model.query(enc, uv, 1, 2, heads=["normals"])


@torch.no_grad()
def test_position_embedding_is_a_component_with_the_old_default(clip):
    """model.position: null builds today's Fourier embedding from position_freqs; same state-dict keys either way."""
    torch.manual_seed(0)
    default = uq4r.create_model("uq4r_tiny")
    torch.manual_seed(0)
    explicit = uq4r.create_model("uq4r_tiny", position={"name": "fourier", "num_freqs": 8})
    sd_a, sd_b = default.state_dict(), explicit.state_dict()
    assert {k: v.shape for k, v in sd_a.items()} == {k: v.shape for k, v in sd_b.items()}
    assert default.position.proj.in_features == 4 * 8
    small = uq4r.create_model("uq4r_tiny", position={"name": "fourier", "num_freqs": 3})
    assert small.position.proj.in_features == 4 * 3
    with pytest.warns(DeprecationWarning, match="'fourier_position' was renamed to 'fourier'"):
        uq4r.create_model("uq4r_tiny", position={"name": "fourier_position"})
    assert uq4r.create_model("uq4r_tiny", query_position=False, target_position=False).position is None


def test_tiling_is_declared_by_the_decoder_not_inspected(monkeypatch):
    """The model passes tile_size only to a decoder class that declares supports_tiling."""
    from uq4r.decoders.cross_attention import CrossAttentionDecoder

    assert uq4r.create_model("uq4r_tiny")._decoder_tiles
    monkeypatch.setattr(CrossAttentionDecoder, "supports_tiling", False)
    model = uq4r.create_model("uq4r_tiny", tile_size=4).eval()
    seen = []
    forward = model.decoder.forward
    monkeypatch.setattr(model.decoder, "forward", lambda *a, **k: seen.append(k) or forward(*a, **k))
    with torch.no_grad():
        model.query(model.encode(torch.rand(1, 2, 3, 28, 28)), torch.zeros(1, 9, 2), 0, 1)
    assert seen == [{}]


def test_dense_only_encoding_skips_cameras_and_matching():
    from test_heads_match import SMALL

    from uq4r.config import load_config
    from uq4r.factory import create_model

    model = create_model(load_config("quickstart", SMALL).model).eval()
    images = torch.rand(1, 2, 3, 56, 56)
    with torch.no_grad():
        full, dense = model.encode(images), model.encode(images, dense_only=True)
    assert full.cameras and full.match and not dense.cameras and not dense.match
    torch.testing.assert_close(dense.dense["depth"], full.dense["depth"])


def test_head_input_is_an_enum_built_from_its_yaml_value_and_rejects_others_in_one_line():
    from uq4r.contracts import HeadInput

    m = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1})
    assert m.head_inputs["depth"] is HeadInput.QS and m.head_inputs["point"] is HeadInput.QC  # YAML `input: qs`
    assert HeadInput("qs_dense") is HeadInput.QS_DENSE and HeadInput.QS_DENSE == "qs_dense"  # a str: configs keep it
    assert f"{HeadInput.QC_MATCH}" == "qc_match" and str(HeadInput.QS) == "qs"
    assert [h.value for h in HeadInput if not h.needs_qc] == ["qs", "qs_dense"]
    with pytest.raises(ValueError) as err:
        uq4r.create_model("uq4r_tiny", **{"heads.depth.input": "qs_dens"})
    msg = str(err.value)
    assert "\n" not in msg and "model.heads.depth" in msg and "'qs_dens'" in msg
    assert all(h.value in msg for h in HeadInput)  # lists every valid value


def test_heads_are_routed_by_their_input_kind(clip):
    from uq4r.contracts import HeadInput
    from uq4r.model import _HEAD_READERS

    assert set(_HEAD_READERS) == set(HeadInput)  # every kind has a reader
    torch.manual_seed(0)
    m = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1}).eval()
    seen = {}
    for name in ("depth", "point"):
        m.heads[name].register_forward_hook(lambda mod, args, out, name=name: seen.update({name: args}))
    with torch.no_grad():
        enc = m.encode(clip[:1, :2])
        uv = torch.rand(1, 5, 2) * 2 - 1
        s, t = torch.zeros(1, 5, dtype=torch.long), torch.ones(1, 5, dtype=torch.long)
        q_s = m._source_query(enc, uv, s)
        m.query(enc, uv, s, t)
    torch.testing.assert_close(seen["depth"][0], q_s)  # qs: q_s itself
    assert len(seen["point"]) == 1 and not torch.allclose(seen["point"][0], q_s)  # qc: the decoder's output
