"""Declared contracts of the extension points, and the check that a model + loss composition fits.

A shape is a tuple of ints (fixed sizes) and names (``"B"``, ``"Q"``, ``"T"``, ``"h"``, ``"w"``:
sizes that vary per call but must agree within one call); ``"..."`` as the first entry means
any leading dimensions (flow parameterizations act on ``(..., C)``).

- :class:`FlowParam`: ``num_channels`` raw channels in, the keys of :data:`FLOW_KEYS` out.
- :class:`QueryHead`: ``provides()`` lists the output keys of ``forward`` with their shapes
  over (B, Q). A head that returns a bare tensor provides one key, its own head name.
- :class:`DenseHead`: ``provides()`` lists per-pixel outputs (B, T, h, w) computed in ``encode``.
- A loss term (``uq4r.losses.base.LossTerm``) lists :class:`Requirement` s: the model outputs it
  reads, each with the head config that provides it.
- A query decoder declares ``supports_tiling = True`` when its forward takes ``tile_size``.
- :class:`HeadInput`: what a query head reads (its config's ``input``), the one list of them.

Naming rule for raw outputs: the pre-activation value of an output ``<key>`` is ``<key>_raw``
(``point_conf_raw``, ``depth_conf_raw``, ``flow_raw``). :data:`RAW_KEY_ALIASES` maps former
names to it, so code that still reads ``depth_conf_logit`` keeps working.

:func:`check_composition` runs when training is composed (``UQ4RModule``): every loss term's
requirements must be provided by a configured head, else a :class:`ContractError` names the
head (and its config) that would provide the missing key.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar

from torch import nn

__all__ = [
    "Shape",
    "ContractError",
    "FlowParam",
    "QueryHead",
    "DenseHead",
    "HeadInput",
    "Requirement",
    "FLOW_KEYS",
    "QUERY_FIELDS",
    "RAW_KEY_ALIASES",
    "canonical_raw_key",
    "shape_matches",
    "format_shape",
    "check_composition",
]

Shape = tuple  # of int | str; see the module docstring

# the standard QueryOutput fields (every other head output lands in ``QueryOutput.raw``)
QUERY_FIELDS = ("point", "flow", "corr", "point_conf", "corr_conf", "depth", "depth_conf")

# former raw-output names -> the ``<key>_raw`` rule (a checkpoint stores weights, not keys, so
# only code and saved prediction dicts can still name them)
RAW_KEY_ALIASES: dict[str, str] = {"depth_conf_logit": "depth_conf_raw"}


# what every flow parameterization returns: the flow and the direction / magnitude the losses read
FLOW_KEYS: dict[str, Shape] = {"flow": ("...", 3), "flow_dir": ("...", 3), "flow_mag": ("...",)}


class ContractError(ValueError):
    """A component or a composition does not meet its declared contract (missing key, wrong shape)."""


class HeadInput(str, Enum):
    """What a query head reads: its config's ``input`` (a str enum, so YAML and stored configs name the value).

    ``qc*`` inputs need the cross-attention decoder's q_c (B, Q, D); ``qs*`` ones only q_s, so
    an extra query set (``uniform``) decodes them without cross-attention.
    """

    QC = "qc"  # q_c
    QC_MATCH = "qc_match"  # q_c and the matcher's output {"uv", "logits", ...} in view t
    QC_UV = "qc_uv"  # q_c and the query's source uv (B, Q, 2)
    QC_DEPTH_CUE = "qc_depth_cue"  # q_c and (B, Q, 3) dense log depth at (uv, s), at the match in t, their change
    QS = "qs"  # q_s
    QS_DENSE = "qs_dense"  # q_s and the dense maps' logs sampled at (uv, s): {key: (B, Q)}

    def __str__(self) -> str:
        return str(self.value)  # messages and YAML dumps name the value ("qs_dense"), not HeadInput.QS_DENSE

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)

    @classmethod
    def parse(cls, value: Any, where: str) -> HeadInput:
        """``value`` ("qs_dense", a HeadInput) -> the member; ValueError naming ``where`` and the valid values."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"{where}: input must be one of {[m.value for m in cls]}, got {value!r}") from None

    @property
    def needs_qc(self) -> bool:
        """Whether the head reads the decoder's q_c (so the cross-attention must run)."""
        return self in _QC_INPUTS

    @property
    def needs_matcher(self) -> bool:
        """Whether the head reads the matcher's output (``model.matcher`` must be set)."""
        return self in (HeadInput.QC_MATCH, HeadInput.QC_DEPTH_CUE)


_QC_INPUTS = frozenset({HeadInput.QC, HeadInput.QC_MATCH, HeadInput.QC_UV, HeadInput.QC_DEPTH_CUE})


def canonical_raw_key(key: str, warn: bool = True) -> str:
    """The current name of an output key (former raw names mapped by :data:`RAW_KEY_ALIASES`)."""
    new = RAW_KEY_ALIASES.get(key)
    if new is None:
        return key
    if warn:
        warnings.warn(
            f"output key '{key}' is now '{new}' (raw outputs are named '<key>_raw')", DeprecationWarning, stacklevel=3
        )
    return new


def format_shape(shape: Shape | None) -> str:
    """("B", "Q", 3) -> "(B, Q, 3)"; None -> "(?)"."""
    return "(?)" if shape is None else "(" + ", ".join(str(d) for d in shape) + ")"


def shape_matches(shape: Shape, actual: Sequence[int], sizes: dict[str, int] | None = None) -> bool:
    """Whether ``actual`` fits the declared ``shape``; named sizes are bound in ``sizes`` (shared across calls)."""
    sizes = {} if sizes is None else sizes
    shape = tuple(shape)
    actual = tuple(int(d) for d in actual)
    if shape and shape[0] == "...":
        tail = shape[1:]
        if len(actual) < len(tail):
            return False
        actual = actual[len(actual) - len(tail) :]
        shape = tail
    if len(shape) != len(actual):
        return False
    for want, got in zip(shape, actual):
        if isinstance(want, int):
            if want != got:
                return False
        elif sizes.setdefault(str(want), got) != got:
            return False
    return True


def _same_declared(a: Shape | None, b: Shape | None) -> bool:
    """Two declarations agree: equal entry by entry, names matching anything but a different int."""
    if a is None or b is None:
        return True
    if len(a) != len(b):
        return False
    return all(x == y or isinstance(x, str) or isinstance(y, str) for x, y in zip(a, b))


class FlowParam(nn.Module):
    """Base of a flow parameterization (``FLOW_PARAMS``): raw (..., num_channels) -> {flow, flow_dir, flow_mag}.

    Subclasses set ``num_channels`` and implement ``forward``; extra keys may be declared by
    overriding ``provides``. ``flow`` is the displacement P(t) - P(s), ``flow_dir`` a direction
    of norm <= 1 and ``flow_mag`` a magnitude >= 0, both read by the flow losses.
    """

    num_channels: ClassVar[int] = 0

    def provides(self) -> dict[str, Shape]:
        """Output keys -> shapes over the raw input's leading dims ("...")."""
        return dict(FLOW_KEYS)


class QueryHead(nn.Module):
    """Base of a query head (``HEADS``): features (B, Q, dim) -> {key: (B, Q, ...)}; declares its keys."""

    def provides(self) -> dict[str, Shape]:
        """Output key -> shape, e.g. {"point": ("B", "Q", 3), "point_raw": ("B", "Q", 3)}."""
        raise NotImplementedError(f"{type(self).__name__} must declare provides()")


class DenseHead(nn.Module):
    """Base of a dense head (``HEADS``, ``model.dense_heads``): pyramid levels -> {key: (B, T, h, w)}."""

    def provides(self) -> dict[str, Shape]:
        """Output key -> shape, e.g. {"depth": ("B", "T", "h", "w")}."""
        raise NotImplementedError(f"{type(self).__name__} must declare provides()")


@dataclass(frozen=True)
class Requirement:
    """A model output a loss term reads.

    key: the output key (``QueryOutput`` field or raw key; for ``source="dense"`` the
        ``enc.dense`` key; for ``source="camera"`` "cameras").
    shape: its declared shape. head / config: the head name and config that provide it
        (used in the error when it is missing). source: "query", "dense" or "camera".
    """

    key: str
    shape: Shape
    head: str
    config: str
    source: str = "query"

    def where(self) -> str:
        """Where the loss reads it, e.g. "raw['flow_mag']", "out.depth", "enc.dense['depth']"."""
        if self.source == "camera":
            return "enc.cameras"
        if self.source == "dense":
            return f"enc.dense['{self.key}']"
        return f"out.{self.key}" if self.key in QUERY_FIELDS else f"raw['{self.key}']"


def _provided(model: Any, query_set: str) -> tuple[dict[str, tuple[str, Shape | None]], list[str]]:
    """{key: (head name, shape)} of the heads ``query_set`` decodes, and the heads that declare nothing."""
    out: dict[str, tuple[str, Shape | None]] = {}
    undeclared: list[str] = []
    for name, head in model.heads.items():
        if query_set != "sampled" and HeadInput(model.head_inputs[name]).needs_qc:
            continue  # extra query sets (uniform) decode only the heads that read q_s
        if not hasattr(head, "provides"):
            undeclared.append(name)
            continue
        try:
            spec = head.provides()
        except NotImplementedError:
            undeclared.append(name)
            continue
        for key, shape in spec.items():
            out[key] = (name, tuple(shape))
    return out, undeclared


def _dense_provided(model: Any) -> dict[str, tuple[str, Shape | None]]:
    """{enc.dense key: (dense head name, shape)}, keyed as ``UniQuery4R.encode`` stores them."""
    out: dict[str, tuple[str, Shape | None]] = {}
    for name, head in model.dense_heads.items():
        try:
            spec = head.provides()
        except (AttributeError, NotImplementedError):  # an undeclared dense head: assume one output under its name
            spec = {name: None}
        for key, shape in spec.items():  # one output keeps the head's name; several get "<head>_<key>"
            out[name if len(spec) == 1 else f"{name}_{key}"] = (name, shape)
    return out


def check_composition(model: Any, loss: Any) -> None:
    """Raise ContractError when a loss term of ``loss`` (TotalLoss) reads an output no configured head of ``model`` gives."""
    dense = _dense_provided(model)
    for term_key, term in loss.terms.items():
        provided, undeclared = _provided(model, term.queries)
        for req in term.requirements():
            drop = f"or drop loss.terms.{term_key}=null"
            if req.source == "camera":
                if getattr(model, "camera_head", None) is None:
                    raise ContractError(
                        f"loss term '{term_key}' needs enc.cameras, provided by the camera head "
                        f"({req.config}), which is not configured: add model.camera_head={req.config} {drop}"
                    )
                continue
            table, prefix = (dense, "model.dense_heads") if req.source == "dense" else (provided, "model.heads")
            if req.key not in table:
                if req.source == "query" and undeclared:
                    warnings.warn(
                        f"loss term '{term_key}' needs {req.where()}, which no declared head provides; "
                        f"head(s) {undeclared} declare no outputs (give them provides())",
                        UserWarning,
                        stacklevel=2,
                    )
                    continue
                have = sorted(table)
                extra = (
                    " (the uniform query set decodes only the heads whose input reads q_s: "
                    f"{[h.value for h in HeadInput if not h.needs_qc]})"
                    if term.queries != "sampled"
                    else ""
                )
                configured = req.head in (model.dense_heads if req.source == "dense" else model.heads)
                state, fix = (
                    (f"which is configured but does not provide it{extra}", "set")
                    if configured
                    else ("which is not configured", "add")
                )
                raise ContractError(
                    f"loss term '{term_key}' needs {req.where()} {format_shape(req.shape)}, provided by head '{req.head}' "
                    f"({req.config}), {state}: {fix} {prefix}.{req.head}={req.config} {drop} "
                    f"(outputs provided: {have})"
                )
            head, shape = table[req.key]
            if not _same_declared(shape, req.shape):
                raise ContractError(
                    f"loss term '{term_key}' needs {req.where()} {format_shape(req.shape)}, but head "
                    f"'{head}' provides {format_shape(shape)}: configure it as {req.config} {drop}"
                )
