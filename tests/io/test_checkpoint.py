"""checkpoint.load_model: the one model loader (own config, another config, overrides the weights allow)."""

from __future__ import annotations

import pytest
import torch

from uq4r.errors import UserError
from uq4r.factory import create_model, load_model
from uq4r.io.checkpoint import read_checkpoint, save_model_checkpoint
from uq4r.io.state_dict import CheckpointError

SMALL = {"dim": 32, "backbone.embed_dim": 32}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    model = create_model("uq4r_tiny", **SMALL)
    path = save_model_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "tiny.pt")
    return model, path


def test_load_model_restores_the_weights_and_records_the_version(saved):
    from uq4r._version import __version__

    model, path = saved
    back = load_model(path)
    assert read_checkpoint(path)["uq4r_version"] == __version__
    sd, sd2 = model.state_dict(), back.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)


def test_load_model_takes_overrides_the_weights_allow_and_names_the_rest(saved):
    _, path = saved
    assert load_model(path, overrides=["model.chunk_size=123"]).chunk_size == 123
    with pytest.raises(UserError, match="--override model.dim=64 does not fit the weights"):
        load_model(path, overrides=["model.dim=64"])


def test_load_model_into_another_config_names_the_mismatch(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match=r"loaded into config 'uq4r_tiny'.*wrong shapes"):
        load_model(path, config="uq4r_tiny")


def test_create_model_lives_above_config():
    """The front door keeps ``uq4r.create_model``; the config layer no longer names the model (no cycle)."""
    import uq4r
    import uq4r.config
    from uq4r.factory import create_model as new

    assert uq4r.create_model is new and not hasattr(uq4r.config, "create_model")
