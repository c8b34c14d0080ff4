"""Dense heads: per-pixel depth from a pyramid level in encode, and the dense scale-invariant loss."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

import uq4r
from uq4r.heads.dense import DenseDepthHead
from uq4r.losses.depth_silog import DenseDepthSILogLoss

SMALL = {"backbone.stem_dims": [8, 8, 16], "backbone.embed_dim": 16, "backbone.depth": 2, "backbone.num_heads": 2}


def test_dense_depth_head_shapes():
    head = DenseDepthHead(dim=8, level=1)
    out = head([torch.randn(2, 8, 3, 10, 12), torch.randn(2, 8, 3, 5, 6)])
    assert out["depth"].shape == (2, 3, 5, 6) and (out["depth"] > 0).all()


def test_model_fills_enc_dense_only_when_configured():
    plain = uq4r.create_model("uq4r_tiny", **{"backbone.depth": 4, "backbone.out_layers": [0, 1, 2, 3]})
    assert plain.encode(torch.rand(1, 2, 3, 28, 28)).dense == {}
    off = uq4r.create_model(
        "quickstart", **SMALL, **{"dense_heads.depth": None, "heads.depth": {"name": "depth", "input": "qs"}}
    )
    assert off.encode(torch.rand(1, 2, 3, 28, 28)).dense == {}  # a dense head switched off by an override
    model = uq4r.create_model("quickstart", **SMALL)
    enc = model.encode(torch.rand(1, 2, 3, 28, 28))
    assert enc.dense["depth"].shape == (1, 2, 14, 14)  # the stride-2 level of a 28 px view


def test_dense_silog_hand_case_and_missing_head():
    depth = torch.rand(2, 3, 8, 8) + 1
    batch = {"depth": depth, "depth_valid": torch.ones(2, 3, 8, 8, dtype=torch.bool)}
    enc = SimpleNamespace(dense={"depth": depth * 2.0})  # full resolution: interpolation is the identity
    val = DenseDepthSILogLoss(lam=0.5)(None, enc, batch)
    assert torch.allclose(val.per_sample, torch.full((2,), 0.5 * math.log(2) ** 2), atol=1e-5)
    assert torch.allclose(DenseDepthSILogLoss(lam=1.0)(None, enc, batch).per_sample, torch.zeros(2), atol=1e-5)
    with pytest.raises(KeyError, match="dense_heads"):
        DenseDepthSILogLoss()(None, SimpleNamespace(dense={}), batch)


def test_query_depth_reads_the_dense_map():
    model = uq4r.create_model("quickstart", **SMALL).eval()  # dense depth head + depth_from_dense
    enc = model.encode(torch.rand(1, 2, 3, 28, 28))
    uv = torch.rand(1, 6, 2) * 2 - 1
    s = torch.tensor([[0, 1, 0, 1, 0, 1]])
    out = model.query(enc, uv, s, s, heads=["depth"])
    from uq4r.decoders.sampling import sample_views

    expected = sample_views(torch.log(enc.dense["depth"])[:, None], uv, s)[..., 0]
    # the q_s residual starts near zero: the answer is the dense map's value at (uv, s)
    assert torch.allclose(torch.log(out.depth), expected, atol=0.05)
    bare = uq4r.create_model("quickstart", **SMALL, **{"dense_heads.depth": None})
    with pytest.raises(ValueError, match="dense heads"):
        bare.query(bare.encode(torch.rand(1, 2, 3, 28, 28)), uv, s, s, heads=["depth"])
