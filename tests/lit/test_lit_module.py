import math

import pytest
import torch
from test_lit_train import TINY_QUICKSTART, _cfg

from uq4r.lit.module import UQ4RModule, warmup_cosine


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
    assert groups["backbone"]["initial_lr"] == pytest.approx(1e-5) and groups["new"]["initial_lr"] == pytest.approx(
        1e-4
    )
    assert (
        opt.defaults["eps"] == 1e-10 and opt.defaults["weight_decay"] == 1e-3 and opt.defaults["betas"] == (0.9, 0.999)
    )
    assert opt.defaults["fused"]  # CPU parameters: one fused kernel, the same update rule
    n_backbone = sum(p.numel() for p in groups["backbone"]["params"])
    assert n_backbone == sum(p.numel() for p in module.model.backbone.parameters())
    assert n_backbone + sum(p.numel() for p in groups["new"]["params"]) == sum(p.numel() for p in module.parameters())


def test_uniform_depth_queries_cover_every_view_and_repeat_per_step():
    module = UQ4RModule(
        _cfg("train.uniform_depth_queries=256", "loss.terms.depth_uniform={name: depth_silog, queries: uniform}")
    )
    batch = {"images": torch.rand(1, 3, 3, 56, 56)}
    uv, s = module.uniform_query_set(batch)
    assert uv.shape == (1, 256, 2) and s.shape == (1, 256)
    assert set(s.unique().tolist()) == {0, 1, 2} and uv.abs().max() < 1
    uv2, s2 = module.uniform_query_set(batch)
    assert torch.equal(uv, uv2) and torch.equal(s, s2)  # a function of (seed, step): exact resume


def test_uniform_set_needs_its_queries():
    with pytest.raises(ValueError, match="uniform_depth_queries"):
        UQ4RModule(_cfg("loss.terms.depth_uniform={name: depth_silog, queries: uniform}"))


def test_training_logs_carry_flow_and_gradient_diagnostics():
    from uq4r.lit.datamodule import UQ4RDataModule, collate

    cfg = _cfg("train.grad_norm_every=1")
    module = UQ4RModule(cfg)
    dm = UQ4RDataModule(cfg, seed=0)
    dm.setup("fit")
    batch = collate([dm.train_set[0]])
    total, logs = module.compute_loss(batch)
    assert {"diag/flow_mag_pred", "diag/flow_mag_true", "diag/flow_dir_raw_norm"} <= set(logs)
    from uq4r.lit.diagnostics import term_grad_norms

    norms = term_grad_norms(module.loss.last_weighted, module.model.backbone.parameters())
    assert set(norms) == {f"diag/grad_norm/{k}" for k in module.loss.terms}
    assert norms["diag/grad_norm/camera"] > 0 and all(torch.isfinite(v) for v in norms.values())


def test_flow_collapse_monitor_warns_once_after_patience():
    from uq4r.lit.diagnostics import FlowCollapseMonitor

    mon = FlowCollapseMonitor(ratio=0.1, patience=3)
    assert not mon.update(1, 0.001, 0.015) and not mon.update(2, 0.001, 0.015)
    assert not mon.update(3, 0.01, 0.015)  # recovered: the count restarts
    mon.update(4, 0.001, 0.015), mon.update(5, 0.001, 0.015)
    with pytest.warns(RuntimeWarning, match="collapsing at step 6"):
        assert mon.update(6, 0.001, 0.015)
    assert not mon.update(7, 0.001, 0.015)  # once


def _quickstart(*extra):
    from uq4r.config import load_config

    return load_config("quickstart", TINY_QUICKSTART + list(extra))


def test_depth_images_are_encoded_alone_and_trained_by_the_dense_term():
    from uq4r.lit.datamodule import UQ4RDataModule, collate

    cfg = _quickstart()
    module = UQ4RModule(cfg)
    dm = UQ4RDataModule(cfg, seed=0)
    dm.setup("fit")
    items = [dm.train_set[0], dm.train_set[1]]
    extra = items[0]["depth_images"]
    assert extra["images"].shape == (2, 3, 56, 56) and extra["depth"].shape == extra["depth_valid"].shape == (2, 56, 56)
    assert not torch.equal(extra["images"], items[0]["images"][:2])  # other scenes than the clip's
    assert torch.equal(dm.train_set[0]["depth_images"]["images"], extra["images"])  # a function of the index
    batch = collate(items)
    assert batch["depth_images"]["images"].shape == (2, 2, 3, 56, 56)
    total, logs = module.compute_loss(batch)
    assert torch.isfinite(total) and float(logs["loss/dense_depth_images"]) > 0
    # the term reads the extra images' own encoding: changing them changes only that term
    other = {**batch, "depth_images": {**batch["depth_images"], "images": batch["depth_images"]["images"].flip(-1)}}
    _, logs2 = module.compute_loss(other)
    assert float(logs2["loss/dense_depth_images"]) != float(logs["loss/dense_depth_images"])
    assert float(logs2["loss/dense_depth"]) == pytest.approx(float(logs["loss/dense_depth"]))


def test_depth_images_need_their_term_and_the_term_its_images():
    with pytest.raises(ValueError, match="no loss term reads them"):
        UQ4RModule(_quickstart("loss.terms.dense_depth_images=null"))
    with pytest.raises(ValueError, match="depth_images.num is 0"):
        UQ4RModule(_quickstart("data.train.depth_images.num=0"))
