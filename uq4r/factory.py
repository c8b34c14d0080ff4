"""The two ways to a model: ``create_model`` (from a config) and ``load_model`` (from a uq4r checkpoint).

``create_model`` builds ``UniQuery4R`` from the config's ``model`` node, then loads the published
weight files that node names (``model.backbone.weights`` / ``model.camera_head.weights``,
``uq4r.io.weights``) into the built parts. ``load_model`` rebuilds the model from a checkpoint's
config and loads its weights strictly; the checkpoint's weights replace any ``weights:`` file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from omegaconf import DictConfig, OmegaConf

from uq4r.config import apply_overrides, load_config
from uq4r.errors import UserError

if TYPE_CHECKING:
    import torch

    from uq4r.model import UniQuery4R

__all__ = ["create_model", "load_model"]


def create_model(
    name_or_path_or_cfg: str | os.PathLike | Mapping[str, Any] | DictConfig = "uq4r_tiny", **overrides: Any
) -> UniQuery4R:
    """timm-style entry point: build UniQuery4R from a shipped name, YAML path or config.

    ``overrides`` address the ``model`` section: ``create_model("uq4r_tiny", dim=32)`` or
    ``create_model("uq4r_tiny", **{"decoder.num_blocks": 1})``. The resolved config is kept
    as ``model.config`` (and saved with every checkpoint); the reports of the ``weights:`` files
    loaded are kept as ``model.published_weights``.
    """
    from uq4r.io.weights import apply_published_weights, pop_weights
    from uq4r.model import UniQuery4R  # torch-heavy: loaded when a model is built

    cfg = load_config(name_or_path_or_cfg)
    if "model" not in cfg:
        # a bare model node was passed
        cfg = OmegaConf.create({"model": cfg})
    cfg = apply_overrides(cfg, {f"model.{k}": v for k, v in overrides.items()})
    plain = OmegaConf.to_container(cfg.model, resolve=True)
    if not isinstance(plain, dict):
        raise TypeError(f"the model config must be a mapping, got {type(plain).__name__}")
    node: dict[str, Any] = {str(k): v for k, v in plain.items()}
    backbone, camera_head, weights = pop_weights(node.get("backbone"), node.get("camera_head"))
    for key, part in (("backbone", backbone), ("camera_head", camera_head)):
        if key in node:
            node[key] = part
    model = UniQuery4R.from_config(node)
    model.config = cfg
    model.published_weights = apply_published_weights(model, weights)
    return model


def load_model(
    path: str | os.PathLike,
    map_location: str | torch.device = "cpu",
    *,
    config: Any = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> UniQuery4R:
    """Rebuild the model from a checkpoint's config (or ``config``) and load its weights strictly -> UniQuery4R.

    The one model loader of the package (prediction, evaluation, sweeps and quickstart use it).
    ``overrides`` (dotlist) apply to that config; one that changes the architecture cannot apply to the
    weights and fails with a UserError naming it.
    """
    from uq4r.io.checkpoint import checkpoint_config, model_state_dict, read_checkpoint
    from uq4r.io.state_dict import check_state_dict
    from uq4r.io.weights import published_weights_skipped

    ckpt = read_checkpoint(path)
    cfg = load_config(checkpoint_config(ckpt) if config is None else config, list(overrides))
    with published_weights_skipped():  # the checkpoint's weights replace any `weights:` file
        model = create_model(cfg)
    sd = model_state_dict(ckpt)
    if overrides:
        from uq4r.io.state_dict import mismatched_keys

        bad = mismatched_keys(model.state_dict(), sd)
        if bad:
            raise UserError(
                f"--override {' '.join(overrides)} does not fit the weights of checkpoint {path} "
                f"({len(bad)} tensors differ, e.g. {bad[0]}); drop it or evaluate a matching checkpoint"
            )
    src = f"checkpoint {path}" + (f" (loaded into config {config!r})" if config is not None else "")
    check_state_dict(model, sd, src)
    model.load_state_dict(sd, strict=True)
    return model.to(map_location)
