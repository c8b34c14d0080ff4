"""corr_offset / corr_from_match: start at their base position; the model wires their inputs or says what is missing."""

from __future__ import annotations

import pytest
import torch

from uq4r.config import load_config
from uq4r.factory import create_model
from uq4r.heads.match import CorrFromPosition

SMALL = [
    "model.dim=16",
    "model.backbone.stem_dims=[8,8,16]",
    "model.backbone.embed_dim=16",
    "model.backbone.depth=2",
    "model.backbone.num_heads=2",
    "model.backbone.out_dim=16",
    "model.decoder.num_blocks=1",
]


def test_head_starts_at_its_base_and_checks_shapes() -> None:
    head = CorrFromPosition(dim=8)
    x, base = head.example_inputs()
    torch.testing.assert_close(head(x, base)["corr"], base, atol=0.05, rtol=0)
    with pytest.raises(ValueError, match="base uv"):
        head(x, base[:, :3])


@pytest.mark.parametrize(
    "extra",
    [
        ["model.heads.corr={name: corr_offset, input: qc_uv}"],
        [
            "model.matcher={name: global_match, level: 1, match_dim: 8}",
            "model.heads.corr={name: corr_from_match, input: qc_match}",
        ],
    ],
)
def test_model_feeds_the_position_to_the_head(extra: list[str]) -> None:
    torch.manual_seed(0)
    model = create_model(load_config("quickstart", SMALL + extra).model).eval()
    enc = model.encode(torch.rand(1, 2, 3, 56, 56))
    uv = torch.rand(1, 7, 2) * 2 - 1
    s, t = torch.zeros(1, 7, dtype=torch.long), torch.ones(1, 7, dtype=torch.long)
    out = model.query(enc, uv, s, t)
    assert out.corr.shape == (1, 7, 2) and torch.isfinite(out.corr).all()
    if "qc_uv" in extra[0]:
        torch.testing.assert_close(out.corr, uv, atol=0.05, rtol=0)  # near-zero displacement at init
    chunked = model.query(enc, uv, s, t, chunk_size=3)
    torch.testing.assert_close(chunked.corr, out.corr)


def test_match_input_without_a_matcher_is_refused_at_build() -> None:
    cfg = load_config(
        "quickstart", SMALL + ["model.matcher=null", "model.heads.corr={name: corr_from_match, input: qc_match}"]
    )
    with pytest.raises(ValueError, match="no matcher"):
        create_model(cfg.model)


def test_match_head_returns_logits_in_training_only() -> None:
    from uq4r.heads.match import CorrFromMatch

    head = CorrFromMatch(dim=8)
    x, match = head.example_inputs()
    assert set(head.train()(x, match)) == {"corr", "match_logits", "match_cells", "match_size"} == set(head.provides())
    assert set(head.eval()(x, match)) == {"corr"} == set(head.provides())
    with pytest.raises(ValueError, match="matcher"):
        head(x, match["uv"])


def test_training_outputs_of_chunked_queries_concatenate() -> None:
    """match_logits / match_cells join along the query axis; the level size (2,) is shared by every chunk."""
    torch.manual_seed(0)
    model = create_model(load_config("quickstart", [*SMALL, "model.matcher.own_features=8"]).model).train()
    enc = model.encode(torch.rand(1, 2, 3, 56, 56))
    uv = torch.rand(1, 7, 2) * 2 - 1
    s, t = torch.zeros(1, 7, dtype=torch.long), torch.ones(1, 7, dtype=torch.long)
    whole, chunked = model.query(enc, uv, s, t), model.query(enc, uv, s, t, chunk_size=3)
    assert chunked.raw["match_logits"].shape == whole.raw["match_logits"].shape == (1, 7, 81)
    assert torch.equal(chunked.raw["match_cells"], whole.raw["match_cells"])
    assert chunked.raw["match_size"].tolist() == [14, 14]
    torch.testing.assert_close(chunked.corr, whole.corr)
