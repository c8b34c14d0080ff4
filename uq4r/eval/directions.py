"""Every number evaluation reports, registered in ``METRICS``: its direction, and the plugin metrics computed from heads.

A metric is a class registered in ``uq4r.registry.METRICS`` that declares which way is better
(``higher_is_better``) and the model outputs it reads (``requires``: ``QueryOutput`` fields or
raw keys of a head, e.g. ``"motion_prob"``). The protocol's own numbers (WorldTrack, camera,
video depth, diagnostics) are registered as :class:`BuiltinMetric` entries: ``uq4r.eval.scoring``
computes them, the registry only declares them. Any other registered metric is computed by
:func:`registered_metrics` on every evaluation clip with tracks whose model provides what it
reads, so a new head's metric lands in ``eval.json`` / ``eval.md`` (and sweep tables) beside the
built-in ones. Sweeps and reports ask :func:`higher_is_better`, which reads the registered class's
``higher_is_better``: the direction lives on the class, nowhere else.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import torch

from uq4r.geometry.motion import DYNAMIC_PATH_THRESHOLD_M, dynamic_track_mask
from uq4r.registry import METRICS

__all__ = [
    "Metric",
    "BuiltinMetric",
    "PercentWithin",
    "EndPointError",
    "PoseAUC",
    "TrajectoryError",
    "DepthRelativeError",
    "DepthAccuracy",
    "Agreement",
    "PixelError",
    "builtin_metric_names",
    "higher_is_better",
    "registered_metrics",
    "plugin_metric_names",
    "format_registered_table",
]


class Metric:
    """Base of a registered metric (``METRICS``): one number per evaluation clip, averaged like the built-in ones.

    Subclasses set ``higher_is_better`` (torchmetrics' name for the direction) and ``requires``
    (the model outputs read, on the frame-0 track queries) and implement :meth:`compute`.
    ``requires_clip`` lists the clip keys it reads (default: the ground-truth tracks). The
    reported key is the registered name. A ValueError from ``compute`` (undefined on this
    clip) reports NaN with a warning.
    """

    higher_is_better: ClassVar[bool]
    requires: ClassVar[tuple[str, ...]] = ()
    requires_clip: ClassVar[tuple[str, ...]] = ("trajectories", "track_valid")

    def compute(self, outputs: Mapping[str, Any], clip: Mapping[str, Any]) -> float:
        """outputs {key: (T, N, ...)} per target frame t and frame-0 track; clip: tracks (T, N, 3), track_valid,
        track_dynamic (T, N) (WorldTrack's moving subset) -> one float."""
        raise NotImplementedError(f"{type(self).__name__} must implement compute()")


class BuiltinMetric(Metric):
    """A number the evaluation protocol computes itself (``uq4r.eval.scoring``); registered for its direction."""

    builtin: ClassVar[bool] = True


def _builtin(*keys: str) -> Callable[[type[BuiltinMetric]], type[BuiltinMetric]]:
    """Register a BuiltinMetric class under every key ``uq4r.eval.evaluate`` reports with its meaning."""

    def deco(cls: type[BuiltinMetric]) -> type[BuiltinMetric]:
        for key in keys:
            METRICS.register(key)(cls)
        return cls

    return deco


@_builtin("dyn_point_apd", "point_apd", "flow_tau", "flow_tau_t1")
class PercentWithin(BuiltinMetric):
    """WorldTrack APD / tau: percent of points or flows within the distance thresholds (higher is better)."""

    higher_is_better = True


@_builtin(
    "dyn_point_epe",
    "point_epe",
    "point_epe_unaligned",
    "flow_epe",
    "flow_epe_unaligned",
    "flow_epe_t1",
    "flow_epe_t1_unaligned",
)
class EndPointError(BuiltinMetric):
    """End-point error of points or scene flow in metres (lower is better)."""

    higher_is_better = False


@_builtin("auc@5", "auc@30")
class PoseAUC(BuiltinMetric):
    """Camera pose AUC fraction at an angle threshold (higher is better)."""

    higher_is_better = True


@_builtin("ate", "rpe_trans", "rpe_rot")
class TrajectoryError(BuiltinMetric):
    """Camera trajectory error: ATE, relative translation / rotation error (lower is better)."""

    higher_is_better = False


@_builtin("depth_abs_rel")
class DepthRelativeError(BuiltinMetric):
    """Video depth absolute relative error (lower is better)."""

    higher_is_better = False


@_builtin("depth_delta1")
class DepthAccuracy(BuiltinMetric):
    """Video depth share within 1.25x of the truth (higher is better)."""

    higher_is_better = True


@_builtin("depth_pearson", "flow_cos_t1", "flow_cos_t1_lateral", "flow_axial_r_t1")
class Agreement(BuiltinMetric):
    """Alignment-free diagnostics: correlation or cosine with the truth (higher is better)."""

    higher_is_better = True


@_builtin("corr_px_median")
class PixelError(BuiltinMetric):
    """Median 2D correspondence error in pixels, an alignment-free diagnostic (lower is better)."""

    higher_is_better = False


def builtin_metric_names() -> list[str]:
    """Registered metrics that the evaluation protocol computes itself (``uq4r.eval.scoring``)."""
    return [n for n in METRICS.list() if _is_builtin(n)]


def _is_builtin(name: str) -> bool:
    return bool(getattr(METRICS.get(name), "builtin", False))


def higher_is_better(name: str) -> bool:
    """Direction of a reported metric (any ``METRICS`` entry); ``"<dataset>/<key>"`` and ``"<key>|<group>"`` take the key's."""
    key = name.rsplit("/", 1)[-1].split("|", 1)[0]
    if key in METRICS:
        up = getattr(METRICS.get(key), "higher_is_better", None)
        if isinstance(up, bool):
            return up
        raise KeyError(f"metric '{key}' is registered without a boolean higher_is_better")
    raise KeyError(
        f"metric '{name}' has no declared direction; known metrics: {METRICS.list()} (register a "
        "uq4r.eval.directions.Metric subclass in METRICS, or list it in the sweep's higher_is_better / lower_is_better)"
    )


def plugin_metric_names() -> list[str]:
    """Registered metrics that evaluation computes through :func:`registered_metrics` (not the built-in ones)."""
    return [n for n in METRICS.list() if not _is_builtin(n)]


def registered_metrics(out: Any, clip: Mapping[str, Any], n_frames: int, who: str) -> dict[str, float]:
    """QueryOutput of the frame-0 track queries (1, T*N, ...) + the clip -> {metric: float} of the plugin metrics.

    A metric runs when the model gives every output it ``requires`` and the clip has its
    ``requires_clip`` keys; outputs are folded to (T, N, ...) for it.
    """
    names = plugin_metric_names()
    if not names:
        return {}
    have = dict(out.items())
    T = int(n_frames)
    ctx = dict(clip)
    if "trajectories" in clip and "track_valid" in clip:
        gt, valid = clip["trajectories"].double(), clip["track_valid"].bool()
        ctx["track_dynamic"] = dynamic_track_mask(gt, DYNAMIC_PATH_THRESHOLD_M, valid)[None].expand_as(valid)
    result: dict[str, float] = {}
    for name in names:
        metric = METRICS.build({"name": name})
        needs = tuple(getattr(metric, "requires", ()))
        if any(k not in have for k in needs) or any(k not in ctx for k in getattr(metric, "requires_clip", ())):
            continue  # this model (or clip) lacks what the metric reads: the key is left out, not NaN
        folded = {}
        for k in needs:
            v = have[k][0].detach().float().cpu()  # (T*N, ...)
            folded[k] = v.reshape(T, v.shape[0] // T, *v.shape[1:])
        try:
            with torch.no_grad():
                result[name] = float(metric.compute(folded, ctx))
        except ValueError as err:
            warnings.warn(f"{who}: metric '{name}' undefined ({err}); reported as NaN", RuntimeWarning, stacklevel=2)
            result[name] = math.nan
    return result


def format_registered_table(results: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown table of the plugin metrics in {method: evaluate() output} (datasets + macro average); '' when none."""
    names = [n for n in plugin_metric_names() if any(n in r for r in results.values())]
    if not names:
        return ""
    datasets = list(dict.fromkeys(k.split("/", 1)[0] for r in results.values() for k in r if "/" in k))
    groups = [(ds, f"{ds}/") for ds in datasets] + [("Macro Avg.", "")]
    cols = [f"{n} {'↑' if higher_is_better(n) else '↓'}" for n in names]
    head1 = ["Method"] + [g if j == 0 else "" for g, _ in groups for j in range(len(names))]
    lines = [
        "### Registered metrics (uq4r list metrics; ↑ higher is better, ↓ lower)",
        "",
        "| " + " | ".join(head1) + " |",
        "|" + "|".join(["---"] + [":-:"] * (len(head1) - 1)) + "|",
        "| " + " | ".join([""] + [c for _ in groups for c in cols]) + " |",
    ]
    for method, res in results.items():
        cells = [method]
        for _, prefix in groups:
            for n in names:
                v = res.get(prefix + n)
                ok = isinstance(v, (int, float)) and math.isfinite(float(v))
                cells.append(f"{float(v):.4g}" if ok else "-")  # type: ignore[arg-type]  # ok checks the type
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
