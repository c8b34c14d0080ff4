"""Generic conformance over every registry: build from the smallest test config and run it.

Modules (backbones, decoders, heads, flow parameterizations) run forward on their own
``example_inputs()``, must return finite tensors, and every parameter must get a
gradient. Datasets return a sample that passes the contract checker; losses are
checked in tests/test_losses.py on real model outputs, here they only build.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import Tensor, nn

import uq4r
from uq4r.registry import ALL_REGISTRIES

MODULE_REGISTRIES = ("backbones", "decoders", "heads", "flow_params")


def _tensors(x) -> list[Tensor]:
    if isinstance(x, Tensor):
        return [x]
    if dataclasses.is_dataclass(x):
        return [t for f in dataclasses.fields(x) for t in _tensors(getattr(x, f.name))]
    if isinstance(x, dict):
        return [t for v in x.values() for t in _tensors(v)]
    if isinstance(x, (list, tuple)):
        return [t for v in x for t in _tensors(v)]
    return []


def _cases(kinds):
    return [pytest.param(k, n, id=f"{k}:{n}") for k in kinds for n in ALL_REGISTRIES[k].list()]


@pytest.mark.parametrize("kind,name", _cases(MODULE_REGISTRIES))
def test_module_forward_backward(kind, name):
    reg = ALL_REGISTRIES[kind]
    torch.manual_seed(0)
    module = reg.build(reg.test_config(name))
    assert isinstance(module, nn.Module), f"{kind} '{name}' must build an nn.Module"
    assert hasattr(module, "example_inputs"), f"{kind} '{name}' needs example_inputs()"
    inputs = module.example_inputs()
    outs = _tensors(module(*inputs))
    assert outs, f"{kind} '{name}' returned no tensors"
    for o in outs:
        assert torch.isfinite(o).all(), f"{kind} '{name}' produced non-finite values"
    params = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    if not params:
        return
    loss = sum(o.float().square().mean() for o in outs if o.is_floating_point())
    loss.backward()
    missing = [n for n, p in params if p.grad is None]
    assert not missing, f"{kind} '{name}': parameters without gradient: {missing}"


@pytest.mark.parametrize("kind,name", _cases(["datasets"]))
def test_dataset_sample_contract(kind, name):
    from uq4r.data.sample import validate_sample

    ds = ALL_REGISTRIES[kind].build(ALL_REGISTRIES[kind].test_config(name))
    assert len(ds) >= 1
    validate_sample(ds[0])


@pytest.mark.parametrize("kind,name", _cases(["losses", "metrics"]))
def test_builds_from_test_config(kind, name):
    reg = ALL_REGISTRIES[kind]
    assert reg.build(reg.test_config(name)) is not None


def test_every_registry_is_populated():
    for kind in MODULE_REGISTRIES + ("datasets",):
        assert len(ALL_REGISTRIES[kind]) > 0, kind


def test_full_model_every_parameter_gets_gradient():
    model = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1})
    images = torch.rand(1, 3, 3, 28, 28)
    enc, out = model(images, torch.rand(1, 16, 2) * 2 - 1, torch.randint(0, 3, (1, 16)), torch.randint(0, 3, (1, 16)))
    loss = sum(v.float().square().mean() for _, v in out.items()) + sum(c.square().mean() for c in enc.cameras)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing
