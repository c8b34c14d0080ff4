"""The ``uq4r`` dispatcher and its small sub-commands (demo, list, config)."""

from __future__ import annotations

import pytest

from uq4r.cli import _demo_clip, _model_overrides, main
from uq4r.errors import UserError


def test_demo_overrides_are_yaml_scalars_like_the_other_commands():
    got = _model_overrides(["decoder.num_blocks=1", "model.dim=32", "heads.flow.param.name=cartesian", "x=[1, 2]"])
    assert got == {"decoder.num_blocks": 1, "dim": 32, "heads.flow.param.name": "cartesian", "x": [1, 2]}
    assert isinstance(got["decoder.num_blocks"], int)
    with pytest.raises(UserError, match="key=value"):
        _model_overrides(["dim"])


def test_demo_clip_comes_from_the_generator_or_fails_naming_the_problem():
    import uq4r

    uq4r.register_components()
    clip = _demo_clip(2, 28, 28, seed=0)
    assert tuple(clip.shape) == (1, 2, 3, 28, 28)
    assert float(clip.std()) > 0  # rendered content, not a constant
    with pytest.raises(UserError, match="--views >= 1"):
        _demo_clip(0, 28, 28, seed=0)


def test_demo_applies_a_typed_override(capsys):
    assert (
        main(
            [
                "demo",
                "--views",
                "2",
                "--size",
                "28",
                "28",
                "--queries",
                "8",
                "dim=32",
                "backbone.embed_dim=32",
                "decoder.num_blocks=1",
            ]
        )
        == 0
    )
    assert "params=" in capsys.readouterr().out
