import pytest
from omegaconf import OmegaConf

import uq4r
from uq4r.config import list_configs, load_config


def test_create_model_by_name_and_overrides():
    m = uq4r.create_model("uq4r_tiny")
    assert len(m.decoder.blocks) == 4
    m1 = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1})
    assert len(m1.decoder.blocks) == 1
    assert m1.config.model.decoder.num_blocks == 1


def test_base_composition_and_dotlist():
    cfg = load_config("uq4r_tiny", ["decoder.num_blocks=2", "model.heads.flow.param.name=cartesian"])
    assert cfg.model.decoder.num_blocks == 2  # routed to the model section
    assert cfg.model.decoder.num_heads == 4  # from uq4r_tiny
    assert cfg.model.decoder.mlp_ratio == 4.0  # from base
    assert cfg.model.heads.flow.param.name == "cartesian"


def test_renaming_a_component_drops_its_old_kwargs():
    cfg = load_config("uq4r_tiny", ["model.backbone={name: vggt_tiny}"])
    assert OmegaConf.to_container(cfg.model.backbone) == {"name": "vggt_tiny"}


def test_unknown_override_key_fails_naming_it():
    with pytest.raises(KeyError, match="decodr"):
        load_config("uq4r_tiny", ["model.decodr.num_blocks=1"])
    with pytest.raises(KeyError, match="did you mean 'decoder'"):
        load_config("uq4r_tiny", ["model.decodr.num_blocks=1"])
    with pytest.raises(ValueError, match="key=value"):
        load_config("uq4r_tiny", ["model.dim"])


def test_component_kwargs_are_checked_at_build():
    cfg = load_config("uq4r_tiny", ["model.decoder.num_blokcs=1"])  # allowed in the node ...
    with pytest.raises(TypeError, match="num_blocks"):  # ... but the registry rejects it
        uq4r.create_model(cfg)


def test_unknown_config_name_suggests():
    with pytest.raises(FileNotFoundError, match="uq4r_tiny"):
        load_config("uq4r_tiyn")


@pytest.mark.parametrize("name", [n for n in list_configs() if n.startswith("experiments/")])
def test_every_experiment_config_builds(name):
    m = uq4r.create_model(name)
    assert m.num_parameters() > 0


def test_ablations_are_one_line_deltas():
    assert uq4r.create_model("experiments/flow_cartesian").heads["flow"].param.num_channels == 3
    assert type(uq4r.create_model("experiments/single_scale").fusion).__name__ == "SingleScaleFusion"
    assert len(uq4r.create_model("experiments/ca_blocks_1").decoder.blocks) == 1
