"""Loop timing statistics: one definition for the run's end record and for a log read back.

Period jitter is measured against the sample grid (:func:`period_jitter`), so a
tick that follows skipped releases is not counted as jitter twice; every
distribution is over the finite values only (:func:`distribution`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def distribution(values: ArrayLike, scale: float = 1.0) -> dict[str, float] | None:
    """mean, p50, p99, max, min of the finite values times ``scale``; None if there are none."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)] * scale
    if not v.size:
        return None
    p50, p99 = np.percentile(v, [50, 99])
    return {
        "mean": float(v.mean()),
        "p50": float(p50),
        "p99": float(p99),
        "max": float(v.max()),
        "min": float(v.min()),
    }


def period_jitter(period_s: ArrayLike, k: ArrayLike, h: float) -> np.ndarray:
    """Per tick after the first: |period - its nominal length on the sample grid| (s).

    ``period_s`` is the time from the previous tick's wake-up to this one's (the
    log's column), ``k`` the ticks' sample indexes: a tick that follows skipped
    releases is measured against ``(k_i - k_{i-1}) h``, not against h. The first
    tick has no predecessor and no jitter. For a lock-step log (period = h, k
    consecutive) every value is 0.
    """
    period = np.asarray(period_s, dtype=np.float64).reshape(-1)
    kk = np.asarray(k, dtype=np.float64).reshape(-1)
    if period.size < 2:
        return np.empty(0)
    return np.abs(period[1:] - np.diff(kk) * h)


def timing_stats(
    period_s: ArrayLike,
    k: ArrayLike,
    h: float,
    *,
    wake_lateness_s: ArrayLike | None = None,
    cycle_s: ArrayLike | None = None,
    compute_s: ArrayLike | None = None,
    feedback_age_s: ArrayLike | None = None,
    overrun: ArrayLike | None = None,
) -> dict[str, float]:
    """Timing statistics of a run's ticks, in us unless a count.

    The wall-clock loop's end record; ``info`` reads the same columns back
    through :func:`distribution`. Period jitter is :func:`period_jitter`; wake-up latency is the
    wake-up time minus the release it served (``wake_lateness_s``; not in the log);
    cycle is wake-up to the last command frame; ``overrun`` counts flagged ticks.
    Keys whose input is missing or empty are left out (``cycles`` is always there).
    """
    period = np.asarray(period_s, dtype=np.float64).reshape(-1)
    out: dict[str, float] = {"cycles": float(period.size)}
    us = 1e6
    j = distribution(period_jitter(period, k, h), us)
    if j is not None:
        out.update(jitter_p50_us=j["p50"], jitter_p99_us=j["p99"], jitter_max_us=j["max"])
    lat = distribution(wake_lateness_s, us) if wake_lateness_s is not None else None
    if lat is not None:
        out.update(latency_p50_us=lat["p50"], latency_p99_us=lat["p99"], latency_max_us=lat["max"])
    cyc = distribution(cycle_s, us) if cycle_s is not None else None
    if cyc is not None:
        out.update(cycle_p99_us=cyc["p99"], cycle_max_us=cyc["max"])
    comp = distribution(compute_s, us) if compute_s is not None else None
    if comp is not None:
        out["compute_p99_us"] = comp["p99"]
    age = distribution(feedback_age_s, us) if feedback_age_s is not None else None
    if age is not None:
        out.update(feedback_age_p50_us=age["p50"], feedback_age_max_us=age["max"])
    if overrun is not None:
        out["overrun_ticks"] = float(np.count_nonzero(np.asarray(overrun).reshape(-1)))
    return out
