"""Statistics of repeated or swept runs: intervals for shares and medians, paired
comparisons that count diverged runs.

* :func:`wilson_interval`: the Wilson score interval of a share k/n (Wilson 1927,
  E. B. Wilson, "Probable inference, the law of succession, and statistical
  inference", JASA 22): with z the normal quantile and p = k/n,

      (p + z^2/(2n) -+ z sqrt(p (1 - p)/n + z^2/(4 n^2))) / (1 + z^2/n).

  Unlike the normal ("Wald") interval p -+ z sqrt(p (1 - p)/n) it stays inside
  [0, 1] and does not collapse to a point at k = 0 or k = n.
* :func:`paired_wins`: the paired comparison of two variants over the points at
  which both were run. A run that did not complete (diverged, stopped for
  safety) loses its pairing: it ranks behind any completed run, so the other
  variant wins that point; when neither completed, the point is a tie and is not
  counted (it says nothing about which is better).
* :func:`order_holds`: whether an order of variants holds at one point, with a run
  that did not complete ranked last (after every completed one, tied with any
  other that did not complete, so a strict order holds with at most one of them,
  placed last).
* :func:`common_set`: the points at which every variant completed; medians over
  it compare the variants on the same points, where per-variant medians are taken
  over different subsets when some runs diverged.
* :func:`bootstrap_interval`: a percentile bootstrap interval of a statistic
  (``scipy.stats.bootstrap``), for medians and mean log-ratios.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Mapping
from statistics import NormalDist
from typing import Any

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 2000


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval (module docstring) of the share ``k`` of ``n``;
    (nan, nan) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k = {k}, n = {n}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2) / (1 + z2n)
    half = z * math.sqrt(p * (1 - p) / n + z2n / (4 * n)) / (1 + z2n)
    # At k = 0 (k = n) the lower (upper) end is 0 (1) exactly; rounding would leave 1e-17.
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def completed_value(v: float | None) -> bool:
    """Whether ``v`` is the result of a completed run (a finite number)."""
    return v is not None and math.isfinite(v)


def paired_wins(
    a: Mapping[Any, float | None], b: Mapping[Any, float | None], points: Iterable[Any]
) -> tuple[int, int, int]:
    """(wins of a, points counted, points where neither completed) over ``points``.

    ``a`` and ``b`` map a point to that variant's value there (lower is better):
    a finite number for a completed run, None or NaN for a run that did not complete
    (diverged, safety stop). A point missing from either mapping (not run, or crashed
    for a reason that is not the controller's) is left out. A run that did not
    complete loses to one that did; when both completed the lower value wins (an
    exact tie counts for neither); when neither completed the point is not counted.
    """
    wins = counted = neither = 0
    for p in points:
        if p not in a or p not in b:
            continue
        ca, cb = completed_value(a[p]), completed_value(b[p])
        if not ca and not cb:
            neither += 1
            continue
        counted += 1
        if ca and (not cb or a[p] < b[p]):  # type: ignore[operator]
            wins += 1
    return wins, counted, neither


def order_holds(values: list[float | None]) -> bool:
    """Whether ``values`` (one per variant, in the order to test, lower is better) are
    in strictly increasing order, a run that did not complete (None or NaN) ranking
    last: the order holds iff the completed values increase strictly and at most the
    last variant did not complete."""
    done = [completed_value(v) for v in values]
    if not all(done[:-1]):
        return False
    finite = [v for v, d in zip(values, done, strict=True) if d]
    return all(x < y for x, y in zip(finite, finite[1:], strict=False))


def common_set(results: Mapping[str, Mapping[Any, float | None]]) -> list[Any]:
    """The points (sorted) at which every variant of ``results`` (variant -> point ->
    value) has a completed value."""
    sets = [{p for p, v in per.items() if completed_value(v)} for per in results.values()]
    return sorted(set.intersection(*sets)) if sets else []


def median(values: Iterable[float]) -> float:
    """The median of ``values`` (nan for none)."""
    arr = np.asarray(list(values), dtype=np.float64)
    return float(np.median(arr)) if arr.size else math.nan


def bootstrap_interval(
    values: np.ndarray, stat: Callable[..., Any], seed: int, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """A percentile bootstrap interval of ``stat`` over ``values`` (``scipy.stats.bootstrap``,
    :data:`RESAMPLES` resamples, seeded); the statistic itself twice when there are
    fewer than two distinct values."""
    from scipy.stats import bootstrap

    if values.size < 2 or np.all(values == values[0]):
        v = float(stat(values)) if values.size else math.nan
        return v, v
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = bootstrap(
            (values,),
            stat,
            confidence_level=confidence,
            n_resamples=RESAMPLES,
            method="percentile",
            rng=np.random.default_rng(seed),
            vectorized=True,
        )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


__all__ = [
    "CONFIDENCE",
    "RESAMPLES",
    "bootstrap_interval",
    "common_set",
    "completed_value",
    "median",
    "order_holds",
    "paired_wins",
    "wilson_interval",
]


def median_interval(values: Iterable[float], confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """A distribution-free interval of the median of ``values``: (low, high, coverage).

    The order statistics x_(k) <= x_(n+1-k) of the n sorted values bracket the
    population median with probability 1 - 2 P(B <= k - 1), B ~ Binomial(n, 1/2),
    whatever the distribution (the sign-test interval; e.g. Conover, *Practical
    Nonparametric Statistics*, 3rd ed., section 3.2). ``k`` is the largest with
    P(B <= k - 1) <= (1 - confidence) / 2, so the coverage is at least
    ``confidence``; it is returned, since it is above it by a step of the binomial.
    Below n = 6 no pair reaches 95 %: then the range (k = 1) and its coverage
    1 - 2^(1-n) (93.75 % at n = 5). Values may be inf (a run that did not complete,
    ranked after every completed one); NaN is not a value. (nan, nan, nan) for none.
    """
    xs = sorted(float(v) for v in values)
    n = len(xs)
    if n == 0:
        return math.nan, math.nan, math.nan
    if any(math.isnan(v) for v in xs):
        raise ValueError("median_interval: NaN is not a value (a failed run is inf)")
    alpha = 1.0 - confidence
    tail = 0.0  # P(B <= k - 1) for the k tried, exactly in integers over 2^n
    k = 0
    total = 2**n
    acc = 0
    for i in range(n // 2 + 1):
        acc += math.comb(n, i)  # acc = sum_{j <= i} C(n, j)
        if acc / total <= alpha / 2:
            k, tail = i + 1, acc / total
        else:
            break
    if k == 0:  # no pair reaches the confidence: the range
        k, tail = 1, 1.0 / total
    return xs[k - 1], xs[n - k], 1.0 - 2.0 * tail
