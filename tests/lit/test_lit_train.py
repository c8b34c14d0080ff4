import os

import pytest
import torch

from uq4r.config import load_config
from uq4r.factory import load_model
from uq4r.io.checkpoint import read_checkpoint
from uq4r.lit.freezing import FrozenBackboneEval
from uq4r.lit.train import fit, prepare

TINY = [
    "model.dim=32",
    "model.backbone.embed_dim=32",
    "model.backbone.depth=4",
    "model.backbone.out_layers=[0,1,2,3]",
    "model.decoder.num_blocks=1",
    "data.train.datasets.synthetic.height=56",
    "data.train.datasets.synthetic.width=56",
    "data.train.datasets.synthetic.num_views=3",
    "data.train.datasets.synthetic.num_queries=128",
    "train.checkpoint_every=2",
    "train.log_every=1",
    "train.warmup_steps=2",
]
# The same scale for configs on the hybrid backbone (quickstart and the ablation specs).
TINY_QUICKSTART = [o for o in TINY if not o.startswith("model.backbone.")] + [
    "model.backbone.stem_dims=[8,8,16]",
    "model.backbone.embed_dim=32",
    "model.backbone.depth=2",
    "model.backbone.num_heads=2",
    "model.backbone.out_dim=32",
    "train.uniform_depth_queries=128",
    "data.train.depth_images.num=2",
    "data.train.depth_images.dataset.height=56",
    "data.train.depth_images.dataset.width=56",
]


def _cfg(*extra):
    return load_config("uq4r_tiny", TINY + list(extra))


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    full = fit(_cfg("train.max_steps=6"), tmp_path / "full", progress=False)
    part_dir = tmp_path / "part"
    fit(_cfg("train.max_steps=6", "train.stop_at_step=3"), part_dir, progress=False)
    assert read_checkpoint(part_dir / "checkpoints" / "last.ckpt")["global_step"] == 3
    resumed = fit(_cfg("train.max_steps=6"), part_dir, resume=True, progress=False)
    a = load_model(full).state_dict()
    b = load_model(resumed).state_dict()
    assert read_checkpoint(resumed)["global_step"] == 6
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=0, msg=k)


@pytest.mark.slow
def test_run_folder_holds_config_logs_and_atomic_checkpoint(tmp_path):
    ckpt = fit(_cfg("train.max_steps=2"), tmp_path, progress=False)
    assert (tmp_path / "config.yaml").is_file()
    assert (tmp_path / "csv" / "version_0" / "metrics.csv").is_file()
    assert any((tmp_path / "tb").iterdir())
    assert not [p for p in os.listdir(ckpt.parent) if p.endswith(".tmp")]
    saved = read_checkpoint(ckpt)
    assert "model:" in saved["config_yaml"] and "optimizer_states" in saved
    model = load_model(ckpt)
    assert model.config.model.dim == 32


@pytest.mark.parametrize(
    "override,match",
    [
        ("loss.terms.flow_direction.wieght=3", "wieght"),
        ("loss.terms.point.name=pointt", "Unknown loss 'pointt'"),
        ("data.train.datasets.synthetic.name=synthtic", "Did you mean 'synthetic'"),
        ("train.max_stpes=3", "max_stpes"),
    ],
)
def test_bad_config_fails_before_training(override, match):
    with pytest.raises((KeyError, TypeError, ValueError), match=match):
        prepare(_cfg(override))


@pytest.mark.slow
def test_frozen_backbone_leaves_the_optimizer_and_stays_in_eval_mode(tmp_path):
    module, _ = prepare(_cfg("train.freeze_backbone=true"))
    groups = {g["name"]: g for g in module.configure_optimizers()["optimizer"].param_groups}
    assert set(groups) == {"new"}  # no backbone group: frozen parameters get no optimizer state
    assert not module.model.backbone.training
    module.train()  # what Lightning does at every epoch start
    FrozenBackboneEval().on_train_batch_start(None, module, None, 0)
    assert not module.model.backbone.training and module.model.decoder.training
    before = {k: v.clone() for k, v in module.model.backbone.state_dict().items()}
    ckpt = fit(
        _cfg("train.freeze_backbone=true", "train.max_steps=2", "train.grad_norm_every=1"), tmp_path, progress=False
    )
    after = load_model(ckpt).backbone.state_dict()
    for k, v in after.items():
        assert torch.equal(v, before[k]), k  # same seed, same init: a frozen backbone is untouched by training


def test_unfreeze_last_blocks_trains_only_those(tmp_path):
    module, _ = prepare(_cfg("train.freeze_backbone=true", "train.unfreeze_last_blocks=1"))
    groups = {g["name"]: g for g in module.configure_optimizers()["optimizer"].param_groups}
    last = {id(p) for p in module.model.backbone.blocks[-1].parameters()}
    assert {id(p) for p in groups["backbone"]["params"]} == last | {
        id(p) for p in module.model.backbone.norm.parameters()
    }
    assert module.model.backbone.training  # partly trainable: dropout / drop-path behave as in training
    with pytest.raises(ValueError, match="needs train.freeze_backbone: true"):
        prepare(_cfg("train.unfreeze_last_blocks=1"))


@pytest.mark.slow
def test_a_budget_as_a_cap_leaves_the_schedule_to_the_steps(tmp_path):
    """Sweeps pass their wall-clock cap with anneal_to_budget=False: the LR schedule must not read it."""
    import yaml

    fit(_cfg("train.max_steps=1"), tmp_path / "cap", budget_minutes=5.0, progress=False, anneal_to_budget=False)
    fit(_cfg("train.max_steps=1"), tmp_path / "anneal", budget_minutes=5.0, progress=False)
    cap = yaml.safe_load((tmp_path / "cap" / "config.yaml").read_text())["train"]
    anneal = yaml.safe_load((tmp_path / "anneal" / "config.yaml").read_text())["train"]
    assert cap["time_budget_minutes"] is None and anneal["time_budget_minutes"] == 5.0
