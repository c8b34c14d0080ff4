"""Loss-term contract, shared masked reductions and the weighted total (paper eq. loss).

A term is a registered ``nn.Module`` (``LOSSES``) built from ``{name, weight, overrides, ...}``.
``forward(out, enc, batch)`` returns a :class:`LossValue` with one loss per clip; the
weighting (weight, per-dataset overrides, the outer multipliers of the paper's table) is
applied only by :class:`TotalLoss`, so every term logs its unweighted value. The paper's
weights live in ``configs/base.yaml`` only; a term built without ``weight`` weighs 1.

A term declares what it reads: ``requirements()`` lists the model outputs
(:class:`uq4r.contracts.Requirement`, each naming the head that provides it) and
``requires_batch`` the batch keys; ``TotalLoss.prepare(model)`` checks the outputs against
the model's heads before training.

Batch reduction (a choice; the paper trains with one clip per GPU): the total of a term is
``sum_b w_b * L_b * available_b / B``. With per-GPU batch 1 and DDP gradient averaging this
is exactly what the paper optimizes; a sample whose weight is 0 (e.g. PointOdyssey for the
correspondence term) or that has nothing to supervise contributes 0 and never NaN.

Dataset names are matched case-insensitively ignoring spaces, ``-`` and ``_``
(``"Point_Odyssey" == "pointodyssey"``).

Every term runs in float32 with autocast disabled, so bf16 model outputs give finite
losses and gradients (casts back into the bf16 graph are handled by autograd).
"""

from __future__ import annotations

import abc
import copy
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import torch
from torch import Tensor, nn

from uq4r.contracts import Requirement, check_composition
from uq4r.registry import LOSSES, to_plain

__all__ = [
    "LossValue",
    "LossTerm",
    "QuerySet",
    "TotalLoss",
    "normalize_dataset_name",
    "masked_mean",
    "require",
    "batch_datasets",
    "confidence_weighted",
    "discard_outliers",
    "image_size",
]


def normalize_dataset_name(name: str) -> str:
    """Canonical dataset key: lower case without spaces, '-' or '_'."""
    return re.sub(r"[\s_\-]+", "", str(name)).lower()


@dataclass
class LossValue:
    """One term's result: ``per_sample`` (B,) loss per clip, ``available`` (B,) bool, scalar ``logs``."""

    per_sample: Tensor
    available: Tensor
    logs: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.per_sample.ndim != 1 or self.available.shape != self.per_sample.shape:
            raise ValueError(
                f"LossValue needs per_sample (B,) and available (B,), got {tuple(self.per_sample.shape)} "
                f"and {tuple(self.available.shape)}"
            )

    def mean(self) -> Tensor:
        """Unweighted mean over available samples (0 when none is available) -> ()."""
        return masked_mean(self.per_sample, self.available, dim=0)


# -- shared helpers --------------------------------------------------------------------------
def masked_mean(x: Tensor, mask: Tensor, dim: int | tuple[int, ...] | None = None) -> Tensor:
    """Mean of ``x`` where ``mask`` (same shape) over ``dim`` (all if None); 0 where the mask is empty."""
    if x.shape != mask.shape:
        raise ValueError(f"masked_mean: x {tuple(x.shape)} and mask {tuple(mask.shape)} differ")
    # where() rather than x * mask: masked-out entries may be inf/NaN (e.g. 0/0 directions)
    vals = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))
    if dim is None:
        return vals.sum() / mask.sum().clamp_min(1).to(x.dtype)
    return vals.sum(dim) / mask.sum(dim).clamp_min(1).to(x.dtype)


def require(
    batch: Mapping[str, Any], key: str, shape: Sequence[int | None], dtype: torch.dtype | None = None
) -> Tensor:
    """``batch[key]`` checked against ``shape`` (None = any size) and optionally its dtype kind."""
    if key not in batch:
        raise KeyError(f"loss needs batch['{key}'], batch has keys {sorted(batch)}")
    x = batch[key]
    if not isinstance(x, Tensor):
        raise ValueError(f"batch['{key}'] must be a tensor, got {type(x).__name__}")
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = tuple("*" if s is None else s for s in shape)
        raise ValueError(f"batch['{key}'] must have shape {want}, got {tuple(x.shape)}")
    if dtype is torch.bool and x.dtype != torch.bool:
        raise ValueError(f"batch['{key}'] must be bool, got {x.dtype}")
    if dtype is torch.long and (x.is_floating_point() or x.dtype == torch.bool):
        raise ValueError(f"batch['{key}'] must hold integers, got {x.dtype}")
    return x


def require_output(value: Tensor | None, what: str, shape: Sequence[int | None]) -> Tensor:
    """A model output checked against ``shape``; KeyError when the model has no such head."""
    if value is None:
        raise KeyError(
            f"loss needs the model output '{what}', but the model has no head for it (drop the term with null)"
        )
    if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape)):
        want = tuple("*" if s is None else s for s in shape)
        raise ValueError(f"model output '{what}' must have shape {want}, got {tuple(value.shape)}")
    return value.float()


def batch_datasets(batch: Mapping[str, Any], batch_size: int) -> list[str]:
    """``batch['dataset']`` as a list of B names (a bare str is broadcast; missing -> '')."""
    names = batch.get("dataset", "")
    if isinstance(names, str):
        return [names] * batch_size
    names = list(names)
    if len(names) != batch_size:
        raise ValueError(f"batch['dataset'] must list {batch_size} names, got {len(names)}")
    return [str(n) for n in names]


def confidence_weighted(residual: Tensor, logit: Tensor, reg: float) -> Tensor:
    """Confidence-aware residual ``r c - reg log c`` with ``c = 1 + exp(z)``; all shapes (...)."""
    # log(1 + exp(z)) = softplus(z) is exact and stable for any logit
    return residual * (1.0 + torch.exp(logit)) - reg * nn.functional.softplus(logit)


@torch.no_grad()
def discard_outliers(
    residual: Tensor, valid: Tensor, max_residual: float, top_fraction: float, min_count: int
) -> Tensor:
    """Keep-mask (B, Q): drop residuals > ``max_residual``, then the top ``top_fraction`` per sample
    when more than ``min_count`` remain (ties broken by position)."""
    if residual.shape != valid.shape or residual.ndim != 2:
        raise ValueError(
            f"discard_outliers needs residual and valid (B, Q), got {tuple(residual.shape)}, {tuple(valid.shape)}"
        )
    keep = valid & torch.isfinite(residual) & (residual <= max_residual)
    n = keep.sum(1)
    k = torch.where(n > min_count, torch.floor(n.to(torch.float64) * top_fraction).long(), torch.zeros_like(n))
    if int(k.max()) == 0:
        return keep
    masked = torch.where(keep, residual, torch.full_like(residual, -float("inf")))
    order = torch.argsort(masked, dim=1, descending=True, stable=True)
    rank = torch.empty_like(order).scatter_(
        1, order, torch.arange(order.shape[1], device=order.device).expand_as(order)
    )
    return keep & (rank >= k[:, None])


def image_size(enc: Any, batch: Mapping[str, Any]) -> tuple[int, int]:
    """(H, W): ``enc.image_size`` when present, else the size of ``batch['images']``."""
    size = getattr(enc, "image_size", None)
    if size is not None:
        return int(size[0]), int(size[1])
    images = batch.get("images")
    if isinstance(images, Tensor) and images.ndim >= 2:
        return int(images.shape[-2]), int(images.shape[-1])
    raise KeyError("loss needs the image size: enc.image_size or batch['images'] (B, T, 3, H, W)")


# -- the term contract -----------------------------------------------------------------------
class LossTerm(nn.Module, metaclass=abc.ABCMeta):
    """Base of every registered loss term: weight, per-dataset overrides, autocast-free float32 forward.

    Subclasses implement ``compute(out, enc, batch) -> LossValue``; ``forward`` runs it with
    autocast disabled. They declare the model outputs they read (``requirements()``) and the
    batch keys (``requires_batch``); the conformance tests hold them to both.
    """

    requires_batch: tuple[str, ...] = ()

    def __init__(
        self, weight: float | None = None, overrides: Mapping[str, float] | None = None, queries: str = "sampled"
    ) -> None:
        super().__init__()
        self.weight = float(1.0 if weight is None else weight)
        if not isinstance(queries, str) or not queries:
            raise ValueError(f"queries must name a query set ('sampled' or e.g. 'uniform'), got {queries!r}")
        # which query set the term reads: the dataset's sampled queries, or an extra set the
        # training step decodes (``uniform``: train.uniform_depth_queries pixel-centre queries)
        self.queries = queries
        overrides = to_plain(overrides) or {}
        if not isinstance(overrides, Mapping):
            raise ValueError(f"overrides must map dataset name -> weight, got {type(overrides).__name__}")
        self.overrides = {normalize_dataset_name(k): float(v) for k, v in overrides.items()}

    def sample_weights(self, datasets: Sequence[str], device: torch.device | None = None) -> Tensor:
        """Per-sample weights (B,): the override of each sample's dataset, else ``weight``."""
        w = [self.overrides.get(normalize_dataset_name(d), self.weight) for d in datasets]
        return torch.tensor(w, dtype=torch.float32, device=device)

    def requirements(self) -> list[Requirement]:
        """The model outputs this term reads, each with the head that provides it (default: none)."""
        return []

    @abc.abstractmethod
    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """Subclass hook: (QueryOutput, EncodedClip, batch) -> LossValue."""

    def forward(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """(QueryOutput, EncodedClip, collated batch) -> LossValue with per_sample (B,) float32."""
        device_type = _device_type(batch)
        with torch.autocast(device_type=device_type, enabled=False):
            return self.compute(out, enc, batch)

    def extra_repr(self) -> str:
        return f"weight={self.weight}, overrides={self.overrides}"


def _device_type(batch: Mapping[str, Any]) -> str:
    for v in batch.values():
        if isinstance(v, Tensor):
            return v.device.type
    return "cpu"


# -- the weighted total ----------------------------------------------------------------------
@dataclass(frozen=True)
class QuerySet:
    """An extra query set the training step decoded for the loss terms with ``queries: <name>``.

    name: the set's name (``uniform``, ``images``). out: its QueryOutput, or None for a set
    that has no per-query outputs (``images`` is read through ``enc.dense``). batch: the
    batch view its terms read (its own query_uv / query_s / query_t, or depth maps). enc: its
    own EncodedClip (the extra depth images), or None to read the clip's.
    """

    name: str
    out: Any
    batch: Mapping[str, Any]
    enc: Any = None

    def term_args(self, clip_enc: Any) -> tuple[Any, Any, Mapping[str, Any]]:
        """The term's (out, enc, batch): this set's own encoding when it has one, else ``clip_enc``."""
        return self.out, (clip_enc if self.enc is None else self.enc), self.batch


def _by_name(extra: Iterable[QuerySet] | None) -> dict[str, QuerySet]:
    """Extra query sets -> {name: set}; TypeError for anything but a QuerySet, ValueError for a repeated name."""
    sets: dict[str, QuerySet] = {}
    for qs in extra or ():
        if not isinstance(qs, QuerySet):
            raise TypeError(f"an extra query set must be a uq4r.losses.base.QuerySet, got {type(qs).__name__}")
        if qs.name in sets:
            raise ValueError(f"extra query set '{qs.name}' is given twice")
        sets[qs.name] = qs
    return sets


def per_clip(value: LossValue, B: int) -> LossValue:
    """A term's value over B * k samples (k per clip, clip-major) -> the mean over each clip's available ones (B,)."""
    n = value.per_sample.shape[0]
    if n == B:
        return value
    if n % B:
        raise ValueError(f"an extra set's loss has {n} samples, not a multiple of the batch's {B} clips")
    ps, av = value.per_sample.reshape(B, n // B), value.available.reshape(B, n // B)
    return LossValue(masked_mean(ps, av, dim=1), av.any(1), value.logs)


class TotalLoss(nn.Module):
    """Weighted sum of named terms: ``sum_k outer_k * sum_b w_kb L_kb a_kb / B`` (see module docstring).

    terms: key -> term config ``{name (default: key), weight, overrides, **hyper-parameters}``
        or None to drop the term. outer: key -> multiplier (the paper's camera x10).
    forward returns (total (), logs) with ``loss/<key>`` (unweighted mean over available
    samples), ``loss/<key>/<sub>`` (the term's own logs), ``loss/<key>/weighted`` and ``loss/total``.
    """

    def __init__(self, terms: Mapping[str, Mapping[str, Any] | None], outer: Mapping[str, float] | None = None) -> None:
        super().__init__()
        terms = to_plain(terms)
        if not isinstance(terms, Mapping):
            raise ValueError(f"terms must map key -> term config, got {type(terms).__name__}")
        outer = dict(to_plain(outer) or {})
        unknown = sorted(set(outer) - set(terms))
        if unknown:
            raise KeyError(f"outer multipliers for unknown loss term(s) {unknown}; terms are {sorted(terms)}")
        self.terms = nn.ModuleDict()
        for key, cfg in terms.items():
            if cfg is None:
                continue
            cfg = copy.deepcopy(dict(cfg))
            cfg.setdefault("name", key)
            term = LOSSES.build(cfg)
            if not isinstance(term, LossTerm):
                raise TypeError(f"loss term '{key}' ({cfg['name']}) must build a LossTerm, got {type(term).__name__}")
            self.terms[key] = term
        self.outer = {k: float(outer.get(k, 1.0)) for k in self.terms}

    def prepare(self, model: nn.Module) -> TotalLoss:
        """Check before training that ``model``'s heads provide every output the terms read; returns self.

        Raises :class:`uq4r.contracts.ContractError` naming the term, the missing key and the
        head (with its config) that would provide it.
        """
        check_composition(model, self)
        return self

    def term_items(self) -> list[tuple[str, LossTerm]]:
        """(key, term) pairs typed as LossTerm (``__init__`` checks each; ModuleDict types its values as Module)."""
        return [(k, cast(LossTerm, t)) for k, t in self.terms.items()]

    def query_sets(self) -> set[str]:
        """Names of the query sets the terms read besides ``sampled``."""
        return {t.queries for _, t in self.term_items() if t.queries != "sampled"}

    def forward(
        self,
        out: Any,
        enc: Any,
        batch: Mapping[str, Any],
        extra: Iterable[QuerySet] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """(QueryOutput, EncodedClip, batch[, extra QuerySets]) -> (total (), logs).

        An extra set may bring its own encoding (the extra depth images) and B * k samples; its
        per-sample values are then averaged back to the B clips they were drawn for.
        """
        if "query_uv" not in batch:
            raise KeyError("batch needs 'query_uv' (B, Q, 2)")
        B = batch["query_uv"].shape[0]
        device = batch["query_uv"].device
        datasets = batch_datasets(batch, B)
        sets = _by_name(extra)
        total = torch.zeros((), device=device)
        logs: dict[str, Tensor] = {}
        self.last_weighted: dict[str, Tensor] = {}
        for key, term in self.term_items():
            if term.queries == "sampled":
                value = term(out, enc, batch)
            else:
                if term.queries not in sets:
                    raise KeyError(
                        f"loss term '{key}' reads the '{term.queries}' query set, which this step did not decode "
                        f"(sets given: {sorted(sets)}; set train.uniform_depth_queries > 0 for 'uniform')"
                    )
                value = per_clip(term(*sets[term.queries].term_args(enc)), B)
            if value.per_sample.shape != (B,):
                raise ValueError(
                    f"loss term '{key}' returned per_sample {tuple(value.per_sample.shape)}, expected ({B},)"
                )
            w = term.sample_weights(datasets, device) * self.outer[key]
            zero = torch.zeros((), dtype=value.per_sample.dtype, device=device)
            weighted = torch.where(value.available & (w != 0), w * value.per_sample, zero).sum() / B
            total = total + weighted
            self.last_weighted[key] = weighted  # with graph: per-term gradient diagnostics read it
            logs[f"loss/{key}"] = value.mean().detach()
            logs[f"loss/{key}/weighted"] = weighted.detach()
            logs[f"loss/{key}/available"] = value.available.float().mean().detach()
            for sub, v in value.logs.items():
                logs[f"loss/{key}/{sub}"] = v.detach()
        logs["loss/total"] = total.detach()
        return total, logs

    def extra_repr(self) -> str:
        return f"outer={self.outer}"
