"""Paired statistics for sweep tables: variant - reference over matched seeds, its interval, seeds to separate.

A sweep trains every variant with the same seeds, so seed ``s`` of a variant and seed ``s`` of the
reference share the initial weights and the training stream: their difference removes the
seed-to-seed spread both have in common. The interval is either

- ``t``: the paired t interval ``mean(d) +- t_{n-1, 1-a/2} * sd(d) / sqrt(n)`` (the t quantile from
  ``scipy.stats.t`` when scipy is installed, else from :func:`t_quantile_own`), or
- ``bootstrap``: the percentile interval of the mean of ``d`` resampled with replacement (a fixed
  generator seed; with 3 seeds it has only 10 distinct resamples, so prefer ``t`` there).

A difference is *separated* when its interval excludes 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PairedDiff",
    "betainc_reg",
    "t_cdf",
    "t_quantile",
    "t_quantile_own",
    "t_quantile_source",
    "paired_difference",
    "seeds_to_separate",
]


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def betainc_reg(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function I_x(a, b) for a, b > 0 and 0 <= x <= 1."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"betainc_reg: x must lie in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    bt = math.exp(lbt)
    if x < (a + 1.0) / (a + b + 2.0):
        return bt * _betacf(a, b, x) / a
    return 1.0 - bt * _betacf(b, a, 1.0 - x) / b


def t_cdf(x: float, df: float) -> float:
    """CDF of Student's t with ``df`` degrees of freedom at ``x``."""
    if df <= 0:
        raise ValueError(f"t_cdf: degrees of freedom must be > 0, got {df}")
    tail = 0.5 * betainc_reg(df / 2.0, 0.5, df / (df + x * x))
    return 1.0 - tail if x >= 0 else tail


def t_quantile_own(p: float, df: float) -> float:
    """Quantile of Student's t (inverse of :func:`t_cdf`) by bisection then Newton steps; no scipy."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile: p must lie in (0, 1), got {p}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile_own(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
        if hi > 1e12:
            return math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def t_quantile_source() -> str:
    """Which implementation :func:`t_quantile` uses: ``"scipy.stats.t"`` or ``"uq4r (incomplete beta)"``."""
    try:  # scipy is optional: imported where it is used, to learn whether it is there
        import scipy.stats  # noqa: F401
    except ImportError:
        return "uq4r (incomplete beta)"
    return "scipy.stats.t"


def t_quantile(p: float, df: float) -> float:
    """Quantile of Student's t: ``scipy.stats.t.ppf`` when scipy is installed, else :func:`t_quantile_own`."""
    try:  # scipy is optional
        from scipy.stats import t as student_t
    except ImportError:
        return t_quantile_own(p, df)
    return float(student_t.ppf(p, df))


@dataclass(frozen=True)
class PairedDiff:
    """Variant - reference over ``n`` matched seeds: mean, sample sd, interval [lo, hi], separated (0 outside)."""

    n: int
    mean: float
    sd: float
    lo: float
    hi: float
    level: float
    method: str

    @property
    def separated(self) -> bool:
        """True when the interval excludes 0 (needs n >= 2 and a finite interval)."""
        return self.n >= 2 and math.isfinite(self.lo) and math.isfinite(self.hi) and (self.lo > 0 or self.hi < 0)


def _mean_sd(d: Sequence[float]) -> tuple[float, float]:
    n = len(d)
    mu = sum(d) / n
    sd = math.sqrt(sum((x - mu) ** 2 for x in d) / (n - 1)) if n > 1 else math.nan
    return mu, sd


def paired_difference(
    variant: Sequence[float],
    reference: Sequence[float],
    level: float = 0.95,
    method: str = "t",
    n_boot: int = 10000,
    seed: int = 0,
) -> PairedDiff:
    """Paired difference ``variant[i] - reference[i]`` (the same seed at index i) with its ``level`` interval."""
    if len(variant) != len(reference):
        raise ValueError(f"paired_difference: {len(variant)} variant values but {len(reference)} reference values")
    if not 0.0 < level < 1.0:
        raise ValueError(f"paired_difference: level must lie in (0, 1), got {level}")
    d = [float(a) - float(b) for a, b in zip(variant, reference) if math.isfinite(a) and math.isfinite(b)]
    n = len(d)
    if n == 0:
        return PairedDiff(0, math.nan, math.nan, math.nan, math.nan, level, method)
    mu, sd = _mean_sd(d)
    if n < 2:
        return PairedDiff(n, mu, sd, math.nan, math.nan, level, method)
    if method == "t":
        half = t_quantile(0.5 + level / 2.0, n - 1) * sd / math.sqrt(n)
        return PairedDiff(n, mu, sd, mu - half, mu + half, level, method)
    if method == "bootstrap":
        rng = np.random.default_rng(seed)
        arr = np.asarray(d, dtype=np.float64)
        means = arr[rng.integers(0, n, size=(n_boot, n))].mean(axis=1)
        lo, hi = np.quantile(means, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
        return PairedDiff(n, mu, sd, float(lo), float(hi), level, method)
    raise ValueError(f"paired_difference: method must be 't' or 'bootstrap', got {method!r}")


def seeds_to_separate(mean: float, sd: float, level: float = 0.95, max_n: int = 1000) -> int | None:
    """Fewest matched seeds n >= 2 whose paired t interval excludes 0 if ``mean`` and ``sd`` were the truth.

    Solves ``t_{n-1, 1-a/2} * sd / sqrt(n) < |mean|``; None when ``mean`` is 0 or not finite, or when it
    needs more than ``max_n`` seeds; 2 when ``sd`` is 0 and the mean is not.
    """
    if not (math.isfinite(mean) and math.isfinite(sd)) or mean == 0:
        return None
    if sd == 0:
        return 2
    q = 0.5 + level / 2.0
    # t_{n-1} > z, so n >= (z sd / mean)^2 is a lower bound; step up from there
    z = t_quantile(q, 1e6)
    n = max(2, int((z * sd / abs(mean)) ** 2))
    while n <= max_n:
        if t_quantile(q, n - 1) * sd / math.sqrt(n) < abs(mean):
            return n
        n += 1
    return None
