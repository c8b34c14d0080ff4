"""flow_depth_cue: starts as the plain flow head, reads the dense depth at the match, keeps the flow loss off it."""

from __future__ import annotations

import pytest
import torch
from test_heads_match import SMALL as QUICKSTART_SMALL  # the quickstart model at width 16

from uq4r.config import load_config
from uq4r.decoders.sampling import sample_views
from uq4r.factory import create_model
from uq4r.heads.flow import FlowFromDepthCue

SMALL = [*QUICKSTART_SMALL, "model.heads.flow.name=flow_depth_cue", "model.heads.flow.input=qc_depth_cue"]


def test_head_starts_as_the_plain_flow_head_and_checks_shapes() -> None:
    torch.manual_seed(0)
    head = FlowFromDepthCue(dim=8)
    x, cue = head.example_inputs()
    plain = head.param(head.mlp(x))["flow"]
    torch.testing.assert_close(head(x, cue)["flow"], plain, atol=1e-2, rtol=0)  # the cue MLP starts near zero
    assert not torch.equal(head(x, cue)["flow"], head(x, cue + 5)["flow"])  # but it reads the cue
    with pytest.raises(ValueError, match="cue must be"):
        head(x, cue[..., :2])


def _query(model, train: bool = False):
    torch.manual_seed(1)
    model.train(train)
    enc = model.encode(torch.rand(1, 2, 3, 56, 56))
    uv = torch.rand(1, 7, 2) * 2 - 1
    s, t = torch.zeros(1, 7, dtype=torch.long), torch.ones(1, 7, dtype=torch.long)
    return enc, uv, s, t, model.query(enc, uv, s, t)


def test_model_passes_the_dense_log_depth_at_source_and_match() -> None:
    torch.manual_seed(0)
    model = create_model(load_config("quickstart", SMALL).model).eval()
    seen = {}
    model.heads["flow"].register_forward_hook(lambda m, args, out: seen.update(cue=args[1]))
    enc, uv, s, t, out = _query(model)
    ld = torch.log(enc.dense["depth"])[:, None]
    d_s = sample_views(ld, uv, s)[..., 0]
    d_t = sample_views(ld, out.corr, t)[..., 0]  # at init the corr head is the match + a near-zero residual
    assert out.flow.shape == (1, 7, 3) and torch.isfinite(out.flow).all()
    torch.testing.assert_close(seen["cue"][..., 0], d_s)
    torch.testing.assert_close(seen["cue"][..., 1], d_t, atol=0.05, rtol=0)
    torch.testing.assert_close(seen["cue"][..., 2], seen["cue"][..., 1] - seen["cue"][..., 0])


@pytest.mark.parametrize("detach", [True, False])
def test_detach_keeps_the_flow_gradient_off_the_dense_depth_head(detach: bool) -> None:
    model = create_model(load_config("quickstart", [*SMALL, f"model.heads.flow.detach={detach}"]).model)
    torch.nn.init.normal_(model.heads["flow"].cue[-1].weight)  # a cue the flow depends on
    *_, out = _query(model, train=True)
    out.flow.sum().backward()
    grads = [p.grad for p in model.dense_heads["depth"].parameters()]
    reached = any(g is not None and bool(g.abs().sum() > 0) for g in grads)
    assert reached is not detach


def test_cue_input_needs_a_matcher_and_a_dense_depth_head() -> None:
    with pytest.raises(ValueError, match="no matcher"):
        create_model(load_config("quickstart", [*SMALL, "model.matcher=null", "model.heads.corr=null"]).model)
    with pytest.raises(ValueError, match="no dense head 'depth'"):
        create_model(
            load_config(
                "quickstart", [*SMALL, "model.dense_heads.depth=null", "model.heads.depth={name: depth, input: qs}"]
            ).model
        )
