import math

import pytest
import torch

from uq4r.lit.module import UQ4RModule, warmup_cosine
from test_lit_train import _cfg


def test_warmup_then_cosine_to_min():
    assert warmup_cosine(0, 10, 100, 0.01) == pytest.approx(0.1)
    assert warmup_cosine(9, 10, 100, 0.01) == pytest.approx(1.0)
    assert warmup_cosine(10, 10, 100, 0.01) == pytest.approx(1.0)
    assert warmup_cosine(55, 10, 100, 0.01) == pytest.approx(0.01 + 0.99 * 0.5)
    assert warmup_cosine(100, 10, 100, 0.01) == pytest.approx(0.01)
    assert warmup_cosine(500, 10, 100, 0.01) == pytest.approx(0.01)


def test_time_budget_advances_the_decay():
    # a slow machine: 20 % of the steps done but 100 % of the time used -> fully annealed
    assert warmup_cosine(28, 10, 100, 0.0, time_fraction=1.0) == pytest.approx(0.0)
    assert warmup_cosine(28, 10, 100, 0.0, time_fraction=0.5) == pytest.approx(0.5)
    assert warmup_cosine(28, 10, 100, 0.0, time_fraction=0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.2)))


def test_optimizer_groups_follow_the_paper():
    module = UQ4RModule(_cfg("train.backbone_lr_mult=0.1", "train.lr=1e-4", "train.max_steps=10"))
    opt = module.configure_optimizers()["optimizer"]
    groups = {g["name"]: g for g in opt.param_groups}
    assert groups["backbone"]["initial_lr"] == pytest.approx(1e-5) and groups["new"]["initial_lr"] == pytest.approx(1e-4)
    assert opt.defaults["eps"] == 1e-10 and opt.defaults["weight_decay"] == 1e-3 and opt.defaults["betas"] == (0.9, 0.999)
    n_backbone = sum(p.numel() for p in groups["backbone"]["params"])
    assert n_backbone == sum(p.numel() for p in module.model.backbone.parameters())
    assert n_backbone + sum(p.numel() for p in groups["new"]["params"]) == sum(p.numel() for p in module.parameters())
