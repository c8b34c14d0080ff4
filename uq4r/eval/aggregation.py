"""Means over sequences: per dataset, then the unweighted macro average over datasets."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["aggregate"]


def aggregate(per_sequence: Sequence[tuple[str, dict[str, float]]]) -> dict[str, float]:
    """Per-sequence (dataset, metrics) -> per-dataset means ``"<ds>/<key>"`` + top-level unweighted macro average.

    NaN sequence values (already warned about) are left out of a mean; a key with no finite
    value stays NaN. The macro average of a key is over the datasets that report it.
    """
    by_ds: dict[str, list[dict[str, float]]] = {}
    for ds, m in per_sequence:
        by_ds.setdefault(ds, []).append(m)
    out: dict[str, float] = {}
    per_ds: dict[str, dict[str, float]] = {}
    for ds, rows in by_ds.items():
        keys = list(dict.fromkeys(k for r in rows for k in r))
        means = {}
        for k in keys:
            vals = np.array([r[k] for r in rows if k in r], dtype=np.float64)
            fin = vals[np.isfinite(vals)]
            means[k] = float(fin.mean()) if fin.size else math.nan
        means["num_sequences"] = float(len(rows))
        per_ds[ds] = means
        out.update({f"{ds}/{k}": v for k, v in means.items()})
    keys = list(dict.fromkeys(k for m in per_ds.values() for k in m if k != "num_sequences"))
    for k in keys:
        vals = np.array([m[k] for m in per_ds.values() if k in m], dtype=np.float64)
        fin = vals[np.isfinite(vals)]
        out[k] = float(fin.mean()) if fin.size else math.nan
    out["num_sequences"] = float(len(per_sequence))
    out["num_datasets"] = float(len(per_ds))
    return out
