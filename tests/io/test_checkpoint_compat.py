"""A checkpoint written by uq4r 0.1.0 (tests/fixtures/make_compat_checkpoint.py) still loads and predicts the same."""

from __future__ import annotations

from pathlib import Path

import torch

from uq4r.factory import load_model
from uq4r.io.checkpoint import read_checkpoint

DATA = Path(__file__).parents[1] / "fixtures"


def test_v0_1_0_checkpoint_loads_with_its_config() -> None:
    ckpt = read_checkpoint(DATA / "compat_v0_1_0.ckpt")
    assert ckpt["global_step"] == 2
    model = load_model(DATA / "compat_v0_1_0.ckpt")
    assert type(model.backbone).__name__ == "HybridViT"


def test_v0_1_0_checkpoint_predicts_what_it_predicted() -> None:
    io = torch.load(DATA / "compat_v0_1_0_io.pt", weights_only=True)
    model = load_model(DATA / "compat_v0_1_0.ckpt").eval()
    with torch.no_grad():
        out = model.query(model.encode(io["images"]), io["uv"], io["s"], io["t"])
    for key, want in io["outputs"].items():
        got = getattr(out, key)
        assert got.shape == want.shape, key
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5, msg=lambda m, k=key: f"{k}: {m}")
