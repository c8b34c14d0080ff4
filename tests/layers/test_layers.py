"""uq4r.layers: RoPE, attention, FFNs, the block and the activation table; the state-dict keys they keep."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from uq4r import layers
from uq4r.backbones.vggt import VGGT_CAMERA_HEAD_CFGS
from uq4r.layers import (
    ACTIVATIONS,
    Attention,
    Block,
    DropPath,
    Mlp,
    SwiGLUFused,
    apply_rope_2d,
    attention,
    fused,
    get_activation,
    grid_positions,
    maybe_checkpoint,
    resample_abs_pos_embed,
    rope_2d_tables,
)
from uq4r.registry import BACKBONES, HEADS

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- rope
def _rope_by_pairs(t: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """Reference 2D RoPE written as explicit 2x2 rotations of channel pairs (j, j + hd/4) per half."""
    hd = t.shape[-1]
    q = hd // 4
    out = t.clone()
    for half, axis in ((0, 0), (1, 1)):  # first half by row, second by column
        off = half * hd // 2
        for j in range(q):
            theta = pos[:, axis].double() * base ** (-4.0 * j / hd)
            a, b = t[..., off + j].double(), t[..., off + j + q].double()
            out[..., off + j] = (a * theta.cos() - b * theta.sin()).to(t.dtype)
            out[..., off + j + q] = (b * theta.cos() + a * theta.sin()).to(t.dtype)
    return out


def test_rope_equals_explicit_pair_rotations():
    pos = torch.tensor([[0, 0], [1, 1], [2, 5], [7, 3]])
    t = torch.randn(2, 3, 4, 16)
    cos, sin = rope_2d_tables(pos, 16, base=100.0)
    assert cos.shape == sin.shape == (4, 16)
    torch.testing.assert_close(apply_rope_2d(t, cos, sin), _rope_by_pairs(t, pos, 100.0), atol=1e-5, rtol=1e-5)


def test_rope_is_relative_and_identity_at_origin():
    pos = torch.tensor([[0, 0], [2, 5], [3, 7], [7, 1], [8, 3]])
    cos, sin = rope_2d_tables(pos, 8)
    q = torch.randn(1, 1, 1, 8).expand(1, 1, 5, 8)
    k = torch.randn(1, 1, 1, 8).expand(1, 1, 5, 8)
    rq, rk = apply_rope_2d(q, cos, sin), apply_rope_2d(k, cos, sin)
    torch.testing.assert_close(rq[..., 0, :], q[..., 0, :])
    dots = (rq[0, 0, :, None] * rk[0, 0, None, :]).sum(-1)
    torch.testing.assert_close(dots[1, 2], dots[3, 4])  # same offset (1, 2): same score


def test_rope_errors_and_grid_positions():
    with pytest.raises(ValueError, match="divisible by 4"):
        rope_2d_tables(torch.zeros(3, 2, dtype=torch.long), 6)
    with pytest.raises(ValueError, match=r"\(L, 2\)"):
        rope_2d_tables(torch.zeros(3, dtype=torch.long), 8)
    cos, sin = rope_2d_tables(torch.zeros(3, 2, dtype=torch.long), 8)
    with pytest.raises(ValueError, match="do not fit"):
        apply_rope_2d(torch.randn(1, 4, 8), cos, sin)
    pos = grid_positions(2, 3, num_special=2)
    assert pos.tolist() == [[0, 0], [0, 0], [1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]]


def test_rope_tables_follow_low_precision_tokens():
    cos, sin = rope_2d_tables(grid_positions(2, 2, 1), 8)
    t = torch.randn(1, 5, 8, dtype=torch.bfloat16)
    assert apply_rope_2d(t, cos, sin).dtype == torch.bfloat16


# ----------------------------------------------------------------------------- attention
def test_attention_is_softmax_qk_v():
    q, k, v = torch.randn(2, 3, 5, 8), torch.randn(2, 3, 7, 8), torch.randn(2, 3, 7, 8)
    ref = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(8), dim=-1) @ v
    torch.testing.assert_close(attention(q, k, v), ref, atol=1e-5, rtol=1e-5)


def test_attention_module_rope_and_qk_norm_change_the_output():
    torch.manual_seed(0)
    x = torch.randn(2, 6, 16)
    plain = Attention(16, 2, qk_norm=True).eval()
    tables = rope_2d_tables(grid_positions(2, 2, 2), 8)
    assert plain(x).shape == (2, 6, 16)
    assert not torch.allclose(plain(x), plain(x, tables))
    assert set(plain.state_dict()) == {
        f"{m}.{p}" for m in ("qkv", "q_norm", "k_norm", "proj") for p in ("weight", "bias")
    }
    with pytest.raises(ValueError, match="not divisible by num_heads"):
        Attention(10, 3)


# ----------------------------------------------------------------------------- ffn / block
def test_mlp_inplace_gelu_same_as_autograd_path_and_timm_keys():
    torch.manual_seed(0)
    mlp = Mlp(8, 32, 4)
    x = torch.randn(3, 8, requires_grad=True)
    with torch.no_grad():
        fast = mlp(x)
    slow = mlp(x)
    torch.testing.assert_close(fast, mlp.fc2(F.gelu(mlp.fc1(x))).detach())
    torch.testing.assert_close(fast, slow.detach())
    slow.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert set(mlp.state_dict()) == {"fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"}


@pytest.mark.skipif(fused._FUSED_OP is None, reason="this torch build has no oneDNN (mkldnn) fused linear")
def test_fused_epilogues_equal_the_plain_ops_and_run_only_where_exact():
    torch.manual_seed(0)
    lin = torch.nn.Linear(32, 48).to(torch.bfloat16)
    x = torch.randn(2, 5, 32).to(torch.bfloat16)
    res = torch.randn(2, 5, 48).to(torch.bfloat16)
    # reference in float32 from the same bf16 values: the fused op rounds once, the plain path twice
    ref = F.linear(x.float(), lin.weight.float(), lin.bias.float())
    with torch.inference_mode():
        assert fused.fusable(x, lin)
        gelu, add = fused.linear_gelu(x, lin), fused.linear_add(x, lin, res)
        plain = fused.linear_bias(x, lin)
        seq = [lin, torch.nn.ReLU(), torch.nn.Linear(48, 8).to(torch.bfloat16), torch.nn.GELU()]
        layered = fused.run_layers(seq, x)
    assert gelu.shape == add.shape == plain.shape == (2, 5, 48) and gelu.dtype == torch.bfloat16
    torch.testing.assert_close(gelu.float(), F.gelu(ref), atol=0.05, rtol=0.02)
    torch.testing.assert_close(add.float(), ref + res.float(), atol=0.05, rtol=0.02)
    torch.testing.assert_close(plain.float(), ref, atol=0.05, rtol=0.02)
    # run_layers fuses Linear + ReLU and Linear + GELU: the same values as the layers one by one
    w2 = seq[2]
    ref2 = F.gelu(F.linear(F.relu(ref).bfloat16().float(), w2.weight.float(), w2.bias.float()))
    assert layered.shape == (2, 5, 8)
    torch.testing.assert_close(layered.float(), ref2, atol=0.05, rtol=0.03)
    # where nothing fuses (float32, a graph recorded) it is exactly the layers in order
    f32 = [m.float() for m in (torch.nn.Linear(32, 48), torch.nn.ReLU(), torch.nn.Linear(48, 8), torch.nn.GELU())]
    xf = torch.randn(2, 5, 32, requires_grad=True)
    torch.testing.assert_close(fused.run_layers(f32, xf), torch.nn.Sequential(*f32)(xf), rtol=0, atol=0)
    # where fusing would change what runs: recording a graph, float32 weights, inside autocast
    assert not fused.fusable(x, lin)  # grad mode on
    with torch.inference_mode():
        assert not fused.fusable(x, torch.nn.Linear(32, 48))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not fused.fusable(x, lin)


def test_linear_of_concat_is_the_linear_of_the_concatenation():
    torch.manual_seed(0)
    lin = torch.nn.Linear(24, 16)
    a, b = torch.randn(3, 7, 10), torch.randn(3, 7, 14)
    ref = lin(torch.cat([a, b], -1))
    torch.testing.assert_close(fused.linear_of_concat(lin, a, b), ref, rtol=1e-5, atol=1e-5)
    # bf16 inference on CPU: the bias and the second product are the first GEMM's epilogue
    lb = torch.nn.Linear(24, 16).to(torch.bfloat16)
    ab, bb = a.to(torch.bfloat16), b.to(torch.bfloat16)
    with torch.inference_mode():
        assert fused.fusable(ab, lb)
        out = fused.linear_of_concat(lb, ab, bb)
    ref = F.linear(torch.cat([ab, bb], -1).float(), lb.weight.float(), lb.bias.float())
    assert out.shape == (3, 7, 16) and out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, atol=0.05, rtol=0.02)


def test_mlp_residual_argument_adds_after_fc2():
    torch.manual_seed(0)
    mlp = Mlp(8, 32, 4)
    x, r = torch.randn(3, 8), torch.randn(3, 4)
    torch.testing.assert_close(mlp(x, residual=r), mlp(x) + r)
    with torch.inference_mode():
        torch.testing.assert_close(mlp(x, residual=r), mlp(x) + r)


def test_swiglu_width_and_formula():
    ffn = SwiGLUFused(48, 4 * 48)
    assert ffn.hidden_features == 128  # DINOv2: int(192 * 2/3) rounded up to 8
    x = torch.randn(2, 48)
    a, b = ffn.w12(x).chunk(2, dim=-1)
    torch.testing.assert_close(ffn(x), ffn.w3(F.silu(a) * b))
    with pytest.raises(ValueError, match="ffn_layer"):
        layers.make_ffn("geglu", 8, 32)


@pytest.mark.parametrize("qk_norm,init_values", [(True, 0.1), (False, None)])
def test_block_matches_timm_block_keys_and_outputs(qk_norm, init_values):
    """tiny_vit / hybrid_vit used timm's Block on main: same keys, same numbers after loading its weights."""
    from timm.models.vision_transformer import Block as TimmBlock

    torch.manual_seed(0)
    ref = TimmBlock(32, 2, qkv_bias=True, qk_norm=qk_norm, init_values=init_values).eval()
    ours = Block(32, 2, qk_norm=qk_norm, init_values=init_values, norm_eps=1e-6).eval()
    with torch.no_grad():
        for p in ref.parameters():
            p.add_(0.1 * torch.randn_like(p))
    assert {k: v.shape for k, v in ours.state_dict().items()} == {k: v.shape for k, v in ref.state_dict().items()}
    ours.load_state_dict(ref.state_dict(), strict=True)
    x = torch.randn(2, 7, 32)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), ref(x), atol=1e-5, rtol=1e-5)


def test_block_drop_path_only_in_training():
    torch.manual_seed(0)
    blk = Block(16, 2, init_values=1.0, drop_path=0.5)
    x = torch.randn(64, 3, 16)
    blk.eval()
    torch.testing.assert_close(blk(x), blk(x))
    blk.train()
    dp = DropPath(0.5).train()
    kept = (dp(torch.ones(1000, 1)) != 0).float().mean()
    assert 0.4 < kept < 0.6 and set(dp(torch.ones(100, 1)).unique().tolist()) <= {0.0, 2.0}
    with pytest.raises(ValueError, match="drop path"):
        DropPath(1.0)


# ----------------------------------------------------------------------------- position embedding
def test_resample_abs_pos_embed():
    pe = torch.randn(1, 1 + 3 * 3, 8)
    assert resample_abs_pos_embed(pe, 3, 3) is pe  # the trained grid is used as is
    plain = resample_abs_pos_embed(pe, 2, 5)
    offset = resample_abs_pos_embed(pe, 2, 5, offset=0.1)
    assert plain.shape == offset.shape == (1, 1 + 10, 8)
    assert torch.equal(plain[:, 0], pe[:, 0])  # the cls entry is not resampled
    assert not torch.allclose(plain, offset)  # DINOv2's offset moves the sample points
    # A constant grid stays constant whatever the resampling.
    flat = torch.cat([pe[:, :1], torch.ones(1, 9, 8)], dim=1)
    torch.testing.assert_close(resample_abs_pos_embed(flat, 4, 6, antialias=True)[:, 1:], torch.ones(1, 24, 8))
    with pytest.raises(ValueError, match="square grid"):
        resample_abs_pos_embed(torch.randn(1, 1 + 6, 8), 2, 2)


def test_maybe_checkpoint_same_value_and_gradient():
    torch.manual_seed(0)
    blk = Block(16, 2, init_values=0.5)
    x = torch.randn(2, 5, 16, requires_grad=True)
    grads = []
    for enabled in (False, True):
        y = maybe_checkpoint(blk, x, None, enabled=enabled)
        grads.append(torch.autograd.grad(y.square().sum(), x)[0])
    torch.testing.assert_close(grads[0], grads[1])
    with torch.no_grad():  # nothing to recompute without autograd: a plain call
        torch.testing.assert_close(maybe_checkpoint(blk, x, enabled=True), blk(x))


# ----------------------------------------------------------------------------- activations
def test_activation_table_and_restricted_choice():
    x = torch.tensor([-2.0, 0.0, 1.5])
    torch.testing.assert_close(get_activation("inv_log")(x), torch.sign(x) * torch.expm1(x.abs()))
    torch.testing.assert_close(get_activation("expp1")(x), 1 + x.exp())
    assert torch.equal(get_activation("linear")(x), get_activation("identity")(x))
    with pytest.raises(KeyError, match="valid"):
        get_activation("swish")
    with pytest.raises(KeyError, match=r"fl_act 'softplus'.*\['exp', 'linear'\]"):
        get_activation("softplus", ("linear", "exp"), what="fl_act")
    from uq4r.heads import activations as head_acts
    from uq4r.heads import camera

    assert head_acts.ACTIVATIONS is ACTIVATIONS
    assert all(camera.POSE_ACTS[n] is ACTIVATIONS[n] for n in camera.POSE_ACTS)


# ----------------------------------------------------------------------------- imports
def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_layers_is_the_ground_floor_and_vggt_camera_parity_do_not_cycle():
    for path in (ROOT / "uq4r" / "layers").glob("*.py"):
        inner = {m for m in _imports(path) if m == "uq4r" or m.startswith("uq4r.")}
        assert all(m.startswith("uq4r.layers") for m in inner), (path.name, inner)
    vggt = _imports(ROOT / "uq4r" / "backbones" / "vggt.py")
    cam = _imports(ROOT / "uq4r" / "heads" / "camera.py")
    assert not vggt & {"uq4r.heads.camera", "uq4r.apps.parity"}, vggt
    assert not cam & {"uq4r.backbones.vggt", "uq4r.apps.parity"}, cam


# ----------------------------------------------------------------------------- state-dict keys
EXPECTED = json.loads((Path(__file__).parent / "expected_state_dict_keys.json").read_text())


@pytest.mark.parametrize("name", sorted(EXPECTED["backbones"]))
def test_backbone_state_dict_keys_unchanged(name):
    model = BACKBONES.build(BACKBONES.test_config(name))
    got = {k: list(v.shape) for k, v in model.state_dict().items()}
    want = EXPECTED["backbones"][name]
    assert sorted(set(got) ^ set(want)) == [], f"{name}: keys differ from main's layout"
    assert got == want


@pytest.mark.parametrize("name", sorted(EXPECTED["heads"]))
def test_camera_head_state_dict_keys_unchanged(name):
    cfg = HEADS.test_config("camera") if name == "camera" else VGGT_CAMERA_HEAD_CFGS[name.split("@")[1]]
    got = {k: list(v.shape) for k, v in HEADS.build(cfg).state_dict().items()}
    assert got == EXPECTED["heads"][name]
