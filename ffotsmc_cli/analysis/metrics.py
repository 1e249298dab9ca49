"""Metrics beside the MAE of eq. (37): chattering, control effort, peak error, settling and rise time.

Each metric is a plain function on the arrays of a run: the per-tick errors
``e`` (N, n) in rad (revolute joint) or m (prismatic), the applied torque
``tau`` (N, n) in N m (or N), the sample time ``h`` in s. ``docs/metrics.md``
defines them for users; the formulas are repeated in each docstring.

* :func:`chattering_index` -- mean absolute torque increment per second,
  ``C = sum_k |tau(k) - tau(k-1)| / ((N - 1) h)`` (N m/s): the total variation
  of the control signal (Skogestad 2003, J. Process Control 13(4) 291-309,
  "TV") per second of control time. Chattering is a finite-amplitude,
  high-frequency oscillation of the control (Utkin and Lee 2006, "Chattering
  problem in sliding mode control systems", Int. Workshop on Variable Structure
  Systems, 346-350); an oscillation of amplitude A at f Hz adds about 4 A f to
  C, so C grows with both. Per second rather than per tick: for a continuous
  torque it does not depend on h, so runs at 1 ms and 2 ms compare.
* :func:`hf_power_share` -- the share of the torque's power above a stated
  frequency (default :data:`DEFAULT_HF_CUTOFF_HZ`), from an FFT of the
  linearly detrended, Hann-windowed torque (%). The power of the oscillation as
  the measure of chattering follows the averaged-power criterion of
  Perez-Ventura and Fridman ("When is it reasonable to implement the
  discontinuous sliding-mode controllers instead of the continuous ones?
  Frequency domain criteria", Int. J. Robust Nonlinear Control 29(3), 2019; also
  arXiv:1705.09711); here it is normalised by the torque's whole power, so that a
  large torque with a small ripple reads small.
* :func:`effort_rms` -- RMS torque per joint (N m).
* :func:`peak_abs` -- the largest |e| (the peak error of the MAE tables).
* :func:`settling_time` and :func:`rise_time` -- for a run that starts with an
  error or sees a step of the reference: the time after which |e| enters and
  stays within ``band`` times the initial error (default 2 %), and the 10-90 %
  rise time of the response ``1 - e(k)/e(start)``, both with the crossing
  interpolated linearly between samples. ``None`` where they do not apply (no
  initial error, no step); ``inf`` where the run ends before the error settles
  (or rises).

No BLAS anywhere in the arithmetic (no ``@``, ``np.dot``, ``linalg``): sums are
numpy's pairwise ``np.sum`` in a fixed order, so a result does not depend on
the CPU's BLAS kernel. The FFT is numpy's pocketfft, which is not BLAS and
runs in one thread; every metric and the FFT give the same bits with numpy's
AVX2/FMA kernels (X86_V3) turned off, as a CPU without them runs
(``tests/test_metrics.py``; checked on x86-64 only, see ``docs/metrics.md``).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.analysis.mae import (
    CARTESIAN_ROWS,
    FAILED_STATUSES,
    Candidate,
    MaeTable,
    candidate_from_log,
    candidate_from_result,
    peak_deg_mm,
    ranked_columns,
)

#: Settling band: a share of the initial error or of the step.
DEFAULT_BAND = 0.02
#: Frequency above which torque power counts as chattering, Hz. Above the
#: disturbance (10 rad/s = 1.6 Hz in section 4.1), the reference and the
#: closed-loop bandwidth of the paper's gains (lambda1 = eta = 10 rad/s) by more
#: than a decade; below the Nyquist frequency of 2 ms sampling (250 Hz).
DEFAULT_HF_CUTOFF_HZ = 20.0
#: An initial error (or a reference step) smaller than this, in rad or m, is
#: none: settling and rise time do not apply. Below one count of a 20-bit encoder
#: (6e-6 rad), so any error a sensor can see counts.
MIN_INITIAL = 1e-6
#: An initial error is one the run then reduces: no later |e| may exceed it by
#: more than this factor (an overshoot of up to 100 % is still its transient). An
#: error of one encoder count at the start that tracking errors then dwarf is none.
MAX_LATER_RATIO = 2.0
#: A reference step: one increment at least this many times every other one.
STEP_RATIO = 10.0
#: Rise time between these fractions of the response.
RISE_LOW, RISE_HIGH = 0.1, 0.9

#: Metric names in the order of their tables; ``compare --metrics`` takes them.
METRICS = ("mae", "peak", "chattering", "chattering_hf", "effort", "settling", "rise")
#: Names that select more than one metric.
GROUPS = {"chattering": ("chattering", "chattering_hf"), "settling": ("settling", "rise")}
#: Metrics of the torque: joint rows only.
TORQUE_METRICS = ("chattering", "chattering_hf", "effort")

TITLES = {
    "mae": "MAE, eq. (37)",
    "peak": "peak |e|",
    "chattering": "chattering index: mean |tau(k) - tau(k-1)| per second",
    "chattering_hf": "chattering: share of torque power above {cutoff:g} Hz",
    "effort": "control effort: RMS torque",
    "settling": "settling time into and within {band:g} % of the initial error or step",
    "rise": "rise time, 10-90 % of the initial error or step",
}


# --- the metrics on arrays ----------------------------------------------------------------------


def chattering_index(tau: NDArray[np.float64], h: float) -> NDArray[np.float64]:
    """Mean absolute torque increment per second, per joint (N m/s, or N/s).

    ``C_j = sum_{k=1}^{N-1} |tau_j(k) - tau_j(k-1)| / ((N - 1) h)``: the total
    variation of the control (Skogestad 2003, "TV") over the control time it
    spans. For a sampled sine ``A sin(2 pi k / P + phi)`` over whole periods,
    with phi = -pi/P and P a multiple of 4, the mean increment per tick is
    exactly ``4 A cos(pi/P) / P``; as P grows, C tends to ``4 A f`` (f = 1/(P h)).
    NaN for fewer than two samples.
    """
    tau = _columns(tau)
    if tau.shape[0] < 2:
        return np.full(tau.shape[1], math.nan)
    return np.sum(np.abs(np.diff(tau, axis=0)), axis=0) / ((tau.shape[0] - 1) * h)


def hf_power_share(
    tau: NDArray[np.float64], h: float, cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ
) -> NDArray[np.float64]:
    """Share of each joint's torque power above ``cutoff_hz`` (a fraction, 0 to 1).

    The torque is detrended (its least-squares line removed, so that a slow drift
    over the run is not spread over the spectrum as the periodic extension's jump),
    multiplied by a periodic Hann window ``w(k) = (1 - cos(2 pi k / N)) / 2`` (whose
    leakage falls as 1/f^3 against the rectangle's 1/f, so that a large, slow torque
    does not leak into the high band), and transformed by a real FFT. With the
    one-sided power ``P(f_m) = c_m |X(m)|^2`` at ``f_m = m / (N h)`` (c_m = 2 except
    at 0 and the Nyquist bin, which count once, as in Parseval's theorem), the share
    is ``sum_{f_m > cutoff} P(f_m) / sum_m P(f_m)``.

    For two cosines at whole numbers of cycles m1 < m2 in the run, more than two
    bins apart and on either side of the cutoff, the window spreads each over its
    bin and the two next to it in the same proportions, so the share is exactly
    ``A2^2 / (A1^2 + A2^2)``. 0 for a torque that is a straight line (no power
    left); NaN for fewer than four samples or a cutoff at or above the Nyquist
    frequency ``1 / (2 h)``.
    """
    tau = _columns(tau)
    n_samples, n = tau.shape
    if n_samples < 4 or not cutoff_hz < 0.5 / h:
        return np.full(n, math.nan)
    k = np.arange(n_samples, dtype=np.float64)
    kc = k - np.mean(k)
    out = np.empty(n)
    window = 0.5 - 0.5 * np.cos(2.0 * math.pi * k / n_samples)
    freqs = np.fft.rfftfreq(n_samples, d=h)
    weight = np.full(freqs.size, 2.0)
    weight[0] = 1.0
    if n_samples % 2 == 0:
        weight[-1] = 1.0  # the Nyquist bin has no mirror image
    high = freqs > cutoff_hz
    for j in range(n):
        col = tau[:, j]
        centred = col - np.mean(col)
        # Least-squares slope by sums (no BLAS: np.polyfit would call lstsq).
        slope = np.sum(kc * centred) / np.sum(kc * kc)
        spectrum = np.fft.rfft((centred - slope * kc) * window)
        power = weight * (spectrum.real * spectrum.real + spectrum.imag * spectrum.imag)
        total = np.sum(power)
        out[j] = np.sum(power[high]) / total if total > 0 else 0.0
    return out


def effort_rms(tau: NDArray[np.float64]) -> NDArray[np.float64]:
    """RMS torque per joint, ``sqrt(sum_k tau_j(k)^2 / N)`` (N m, or N).

    Not detrended: holding an arm against gravity is effort too. A sampled sine
    ``c + A sin(2 pi k / P + phi)`` over whole periods (P >= 3) has RMS exactly
    ``sqrt(c^2 + A^2 / 2)``. NaN for no samples.
    """
    tau = _columns(tau)
    if tau.shape[0] == 0:
        return np.full(tau.shape[1], math.nan)
    return np.sqrt(np.mean(tau * tau, axis=0))


def peak_abs(e: NDArray[np.float64]) -> NDArray[np.float64]:
    """The largest |e_j(k)| per column, in the unit of ``e`` (NaN for no samples)."""
    e = _columns(e)
    if e.shape[0] == 0:
        return np.full(e.shape[1], math.nan)
    return np.max(np.abs(e), axis=0)


def settling_time(
    e: NDArray[np.float64],
    h: float,
    band: float = DEFAULT_BAND,
    start: int = 0,
    min_initial: float = MIN_INITIAL,
) -> float | None:
    """Time from sample ``start`` until |e| enters and stays within ``band |e(start)|`` (s).

    With ``b = band |e(start)|`` and L the last sample with ``|e(L)| > b``, the
    settling time is ``(L - start + (|e(L)| - b) / (|e(L)| - |e(L+1)|)) h``: the
    last crossing into the band, interpolated linearly between samples. For a
    first-order response ``e(t) = e0 exp(-t/T)`` it is ``T ln(1/band)`` (to
    O(h^2)). A sample that is not finite counts as outside. ``None`` when there is
    no initial error: ``|e(start)| <= min_initial``, or a later ``|e|`` more than
    :data:`MAX_LATER_RATIO` times it (the run's error is not the transient of its
    start); ``inf`` when the last sample is outside the band (the run ended before
    the error settled).
    """
    e = np.asarray(e, dtype=np.float64)[start:]
    if not _has_initial_error(e, min_initial):
        return None
    b = band * abs(float(e[0]))
    a = np.abs(e)
    outside = np.flatnonzero(~(a <= b))  # NaN is outside
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == a.size - 1:
        return math.inf
    return (last + _fraction(a[last], a[last + 1], b)) * h


def rise_time(
    e: NDArray[np.float64],
    h: float,
    start: int = 0,
    low: float = RISE_LOW,
    high: float = RISE_HIGH,
    min_initial: float = MIN_INITIAL,
) -> float | None:
    """Time the response ``y(k) = 1 - e(k)/e(start)`` takes from ``low`` to ``high`` (s).

    The 10-90 % rise time by default: ``t(high) - t(low)``, each the first
    crossing, interpolated linearly between samples. For a first-order response
    ``e(t) = e0 exp(-t/T)``, ``y = 1 - exp(-t/T)`` and the rise time is ``T ln 9``.
    ``None`` when there is no initial error (as :func:`settling_time`); ``inf``
    when y never reaches ``high`` in the run.
    """
    e = np.asarray(e, dtype=np.float64)[start:]
    if not _has_initial_error(e, min_initial):
        return None
    y = 1.0 - e / e[0]
    t = []
    for level in (low, high):
        above = np.flatnonzero(y >= level)
        if above.size == 0:
            return math.inf
        i = int(above[0])
        t.append(i if i == 0 else i - 1 + _fraction(y[i - 1], y[i], level))
    return (t[1] - t[0]) * h


def step_start(ref: NDArray[np.float64], min_size: float = MIN_INITIAL) -> int | None:
    """The sample just after a step of the reference ``ref`` (N,), or None.

    A step is one increment ``|ref(k) - ref(k-1)|`` larger than ``min_size`` and
    than :data:`STEP_RATIO` times every other increment: a constant reference
    with one jump has one, a smooth trajectory none (its increments are alike).
    The first of several equal jumps is not told apart from the others: none.
    """
    d = np.abs(np.diff(np.asarray(ref, dtype=np.float64)))
    if d.size == 0 or not np.all(np.isfinite(d)):
        return None
    k = int(np.argmax(d))
    rest = np.concatenate([d[:k], d[k + 1 :]])
    other = float(np.max(rest)) if rest.size else 0.0
    if d[k] > min_size and d[k] > STEP_RATIO * other:
        return k + 1
    return None


def transient_times(
    e: NDArray[np.float64],
    h: float,
    ref: NDArray[np.float64] | None = None,
    band: float = DEFAULT_BAND,
) -> tuple[list[float | None], list[float | None]]:
    """(settling times, rise times) per column of ``e`` (N, n), each as above.

    Measured from the step of the column's reference ``ref[:, j]`` where it has one
    (:func:`step_start`), else from the first sample (the initial error).
    """
    e = _columns(e)
    settle: list[float | None] = []
    rise: list[float | None] = []
    for j in range(e.shape[1]):
        start = step_start(ref[:, j]) if ref is not None else None
        start = start or 0
        settle.append(settling_time(e[:, j], h, band, start))
        rise.append(rise_time(e[:, j], h, start))
    return settle, rise


def _has_initial_error(e: NDArray[np.float64], min_initial: float) -> bool:
    """Whether ``e`` starts with an error it then reduces: ``|e(0)| > min_initial`` and no
    later finite ``|e|`` above :data:`MAX_LATER_RATIO` ``|e(0)|``."""
    if e.size == 0 or not math.isfinite(e[0]) or abs(e[0]) <= min_initial:
        return False
    later = np.abs(e[1:])
    later = later[np.isfinite(later)]
    return not (later.size and float(np.max(later)) > MAX_LATER_RATIO * abs(float(e[0])))


def _fraction(a0: float, a1: float, level: float) -> float:
    """Where between two samples a0, a1 a straight line through them meets ``level``."""
    if not (math.isfinite(a0) and math.isfinite(a1)) or a0 == a1:
        return 1.0
    return min(1.0, max(0.0, (a0 - level) / (a0 - a1)))


def _columns(x: NDArray[np.float64]) -> NDArray[np.float64]:
    x = np.asarray(x, dtype=np.float64)
    return x.reshape(-1, 1) if x.ndim == 1 else x


# --- a run's rows ----------------------------------------------------------------------------------


def expand(names: Sequence[str]) -> list[str]:
    """The metrics a ``--metrics`` list selects, in table order; ValueError for an unknown one."""
    chosen: set[str] = set()
    for raw in names:
        name = raw.strip().lower()
        if not name:
            continue
        if name == "all":
            chosen.update(METRICS)
        elif name in GROUPS:
            chosen.update(GROUPS[name])
        elif name in METRICS:
            chosen.add(name)
        else:
            known = ", ".join((*METRICS, "all"))
            raise ValueError(f"unknown metric {raw.strip()!r} (one of {known})")
    if not chosen:
        raise ValueError("no metric given")
    return [m for m in METRICS if m in chosen]


def units(metric: str, revolute: Sequence[bool], with_ee: bool) -> dict[str, str]:
    """Row -> unit of ``metric``: joints by kind, then x, y, z (error metrics only)."""
    out: dict[str, str] = {}
    for j, rev in enumerate(revolute):
        out[f"joint{j + 1}"] = {
            "mae": "deg" if rev else "mm",
            "peak": "deg" if rev else "mm",
            "chattering": "N m/s" if rev else "N/s",
            "chattering_hf": "%",
            "effort": "N m" if rev else "N",
            "settling": "s",
            "rise": "s",
        }[metric]
    if with_ee and metric not in TORQUE_METRICS:
        for axis in CARTESIAN_ROWS:
            out[axis] = "s" if metric in ("settling", "rise") else "mm"
    return out


def run_rows(
    log: Any,
    metrics: Sequence[str],
    band: float = DEFAULT_BAND,
    cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ,
) -> dict[str, dict[str, float | None]]:
    """metric -> row -> value of a :class:`~ffotsmc_cli.logs.RunLog`, from its ticks.

    The ticks' ``tau`` is the applied torque, ``e`` the joint error, ``ee - ee_d``
    the Cartesian error. Rows and units as :func:`units`; None where a metric
    does not apply, inf where the run ended before the error settled.
    """
    d = log.data
    with np.errstate(all="ignore"):  # inf - inf in a diverged log
        ee_err = d["ee"] - d["ee_d"] if log.has_ee else None
    return rows_of(
        d["e"], d["tau"], d["x_d"], ee_err, d["ee_d"] if log.has_ee else None, log.sample_time_s,
        log.revolute, metrics, band, cutoff_hz,
    )  # fmt: skip


def rows_of(
    e: NDArray[np.float64],
    tau: NDArray[np.float64],
    x_d: NDArray[np.float64],
    ee_err: NDArray[np.float64] | None,
    ee_d: NDArray[np.float64] | None,
    h: float,
    revolute: Sequence[bool],
    metrics: Sequence[str],
    band: float = DEFAULT_BAND,
    cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ,
) -> dict[str, dict[str, float | None]]:
    """:func:`run_rows` of a run's arrays (N ticks each): ``e`` and ``tau`` (N, n), the
    reference ``x_d`` (N, n), and where there is an end effector its error
    ``ee - ee_d`` and ``ee_d`` (N, 3); a batch computes them from what its tick kernel
    recorded, without a log (``run/batch.py``)."""
    joints = [f"joint{j + 1}" for j in range(e.shape[1])]
    out: dict[str, dict[str, float | None]] = {}
    with np.errstate(all="ignore"):
        for m in metrics:
            if m == "peak":
                out[m] = dict(peak_deg_mm(e, list(revolute), ee_err))
            elif m == "chattering":
                out[m] = dict(zip(joints, map(_none_if_nan, chattering_index(tau, h)), strict=True))
            elif m == "chattering_hf":
                share = hf_power_share(tau, h, cutoff_hz) * 100.0
                out[m] = dict(zip(joints, map(_none_if_nan, share), strict=True))
            elif m == "effort":
                out[m] = dict(zip(joints, map(_none_if_nan, effort_rms(tau)), strict=True))
    want = [m for m in ("settling", "rise") if m in metrics]
    if want:
        settle, rise = transient_times(e, h, x_d, band)
        if ee_err is not None:
            s_ee, r_ee = transient_times(ee_err, h, ee_d, band)
            settle, rise = settle + s_ee, rise + r_ee
        rows = joints + (list(CARTESIAN_ROWS) if ee_err is not None else [])
        for m, vals in (("settling", settle), ("rise", rise)):
            if m in want:
                out[m] = dict(zip(rows, vals, strict=True))
    return out


def _none_if_nan(v: float) -> float | None:
    # NaN from a run too short for the metric (or a cutoff above Nyquist): does not apply.
    # A failed run is "failed" in every table by its status, not by this value.
    return None if math.isnan(v) else float(v)


# --- tables ----------------------------------------------------------------------------------------


@dataclass
class MetricTable:
    """One metric per row (joint or axis) and column (variant or run).

    A value is a number, ``None`` (the metric does not apply: a dash), NaN (the
    run failed) or inf (the run ended before the error settled or rose).
    """

    metric: str
    title: str
    columns: list[str]
    rows: list[str]
    values: dict[str, dict[str, float | None]]
    units: dict[str, str]
    notes: list[str] = field(default_factory=list)

    def _ranked(self) -> MaeTable:
        # Lowest is best for every metric here; MaeTable ranks finite values only.
        nums = {
            c: {r: (math.nan if v is None else v) for r, v in self.values[c].items()} for c in self.columns
        }
        return MaeTable(self.columns, self.rows, nums, self.units, [])

    def best(self, row: str) -> str | None:
        return self._ranked().best(row)

    def ranking(self) -> list[str] | None:
        """Columns lowest first (as :meth:`MaeTable.ranking`); None when no value is finite."""
        t = self._ranked()
        if not any(t.best(r) for r in self.rows):
            return None
        return t.ranking()

    def json_values(self) -> dict[str, dict[str, float | None]]:
        return {c: {r: _json_num(self.values[c].get(r)) for r in self.rows} for c in self.columns}


def _json_num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


@dataclass
class Report:
    """The MAE table of a comparison and the tables of the other metrics, same columns."""

    mae: MaeTable
    tables: list[MetricTable]
    metrics: list[str]
    band: float = DEFAULT_BAND
    cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ

    @property
    def notes(self) -> list[str]:
        out = list(self.mae.notes)
        for t in self.tables:
            out += t.notes
        return out


def build_report(
    cands: Sequence[Candidate],
    rows: Sequence[dict[str, dict[str, float | None]] | None],
    metrics: Sequence[str],
    notes: Sequence[str] = (),
    *,
    band: float = DEFAULT_BAND,
    cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ,
) -> Report:
    """A :class:`Report` of candidate runs and their metric rows (``rows[i]`` of
    ``cands[i]``, None when the run has no log to read): the columns and notes of
    :func:`~ffotsmc_cli.analysis.mae.comparison_table`, a failed run "failed" in
    every table."""
    from ffotsmc_cli.analysis.mae import build_table, mae_for_table

    labels, chosen, out_notes = ranked_columns(cands, notes)
    index = [next(i for i, c0 in enumerate(cands) if c0 is c) for c in chosen]
    mae = build_table(
        {lab: mae_for_table(c.status, c.mae) for lab, c in zip(labels, chosen, strict=True)},
        chosen[0].revolute if chosen else None,
        out_notes,
    )
    revolute = chosen[0].revolute if chosen else []
    with_ee = any(r in CARTESIAN_ROWS for r in mae.rows)
    tables = []
    for m in metrics:
        if m == "mae":
            continue
        u = units(m, revolute, with_ee)
        values: dict[str, dict[str, float | None]] = {}
        for lab, c, i in zip(labels, chosen, index, strict=True):
            got = rows[i].get(m, {}) if rows[i] is not None else {}
            failed = c.status in FAILED_STATUSES or rows[i] is None
            values[lab] = {r: (math.nan if failed else got.get(r)) for r in u}
        title = TITLES[m].format(band=band * 100.0, cutoff=cutoff_hz)
        table = MetricTable(m, title, labels, list(u), values, u)
        if m in ("settling", "rise"):
            late = [f"{lab} {r}" for lab in labels for r in u if values[lab][r] == math.inf]
            if late:
                what = "did not settle" if m == "settling" else "did not reach 90 %"
                table.notes.append(f"{m}: {what} before the run ended: {', '.join(late)}")
        tables.append(table)
    return Report(mae, tables, list(metrics), band, cutoff_hz)


def report_from_results(
    results: Sequence[Any],
    plant: str,
    metrics: Sequence[str],
    notes: Sequence[str] = (),
    *,
    band: float = DEFAULT_BAND,
    cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ,
) -> Report:
    """The report of a comparison's runs (``run.setup.RunResult``), metrics read from their logs."""
    from ffotsmc_cli.logs import LogError, read_log

    cands = [candidate_from_result(r, plant) for r in results]
    rows: list[dict[str, dict[str, float | None]] | None] = []
    for r, c in zip(results, cands, strict=True):
        if c.status in FAILED_STATUSES:
            rows.append(None)  # "failed" in every table, as in the MAE table
            continue
        try:
            rows.append(run_rows(read_log(r.log_path), metrics, band, cutoff_hz))
        except (LogError, OSError):
            rows.append(None)
    return build_report(cands, rows, metrics, notes, band=band, cutoff_hz=cutoff_hz)


def report_from_logs(
    paths: Sequence[str],
    metrics: Sequence[str],
    *,
    band: float = DEFAULT_BAND,
    cutoff_hz: float = DEFAULT_HF_CUTOFF_HZ,
) -> Report:
    """The report of finished logs, one column each, every log read once."""
    from ffotsmc_cli.logs import read_log

    cands, rows = [], []
    for p in paths:
        log = read_log(p)
        cands.append(candidate_from_log(log))
        rows.append(run_rows(log, metrics, band, cutoff_hz))
    return build_report(cands, rows, metrics, band=band, cutoff_hz=cutoff_hz)


# --- rendering -------------------------------------------------------------------------------------


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"  # does not apply
    if math.isnan(v):
        return "failed"  # diverged or crashed; the notes say which
    if math.isinf(v):
        return "not settled"
    return f"{v:.5g}" if v == 0 or abs(v) >= 1e-3 else f"{v:.4e}"


def render_report(report: Report, fmt: str) -> str:
    """``table``, ``markdown``, ``csv`` or ``json`` of every selected metric.

    JSON: the MAE table's object (``units``, ``mae``, ``best``, ``ranking``,
    ``notes``) when MAE is selected, and each other metric under its name as
    ``{column: {row: number or null}}``, with ``metric_units`` and the settings
    used (``band``, ``hf_cutoff_hz``). CSV: one row per metric and row.
    """
    from ffotsmc_cli.analysis.mae import render as render_mae

    with_mae = "mae" in report.metrics
    if fmt == "json":
        out: dict[str, Any] = report.mae.to_json() if with_mae else {}
        for t in report.tables:
            out[t.metric] = t.json_values()
        out["metric_units"] = {
            **({"mae": {r: report.mae.units[r] for r in report.mae.rows}} if with_mae else {}),
            **{t.metric: t.units for t in report.tables},
        }
        out["band"] = report.band
        out["hf_cutoff_hz"] = report.cutoff_hz
        out["notes"] = report.notes
        return json.dumps(out, indent=2)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["metric", "row", "unit", *report.mae.columns, "best"])
        if with_mae:
            for line in list(csv.reader(io.StringIO(render_mae(report.mae, "csv"))))[1:]:
                w.writerow(["mae", *line])
        for t in report.tables:
            for r in t.rows:
                cells = [_csv_num(t.values[c].get(r)) for c in t.columns]
                w.writerow([t.metric, r, t.units[r], *cells, t.best(r) or ""])
        return buf.getvalue()
    parts = []
    if with_mae:
        mae = MaeTable(report.mae.columns, report.mae.rows, report.mae.values, report.mae.units, [])
        parts.append(_heading(TITLES["mae"], fmt) + render_mae(mae, fmt))
    for t in report.tables:
        parts.append(_heading(t.title, fmt) + _render_table(t, fmt))
    text = "\n".join(parts)
    return text + "".join(f"note: {n}\n" for n in report.notes)


def _csv_num(v: float | None) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v))


def _heading(title: str, fmt: str) -> str:
    return f"### {title}\n\n" if fmt == "markdown" else f"{title}\n\n"


def _render_table(t: MetricTable, fmt: str) -> str:
    """The layout of :func:`~ffotsmc_cli.analysis.mae.render`, lowest of a row marked."""
    header = ["", "unit", *t.columns]
    lines = []
    for r in t.rows:
        best = t.best(r)
        cells = []
        for c in t.columns:
            s = _fmt(t.values[c].get(r))
            cells.append(f"**{s}**" if fmt == "markdown" and c == best else (s + " *" if c == best else s))
        lines.append([r, t.units[r], *cells])
    ranking = t.ranking()
    order = "Order (lowest first): " + " < ".join(ranking) if ranking else ""
    mark = "Lowest of each row in bold. " if fmt == "markdown" else "* lowest of the row. "
    footer = mark + order if ranking else "No values to order (- : does not apply)."
    if fmt == "markdown":
        out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        out += ["| " + " | ".join(row) + " |" for row in lines]
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(header, *lines, strict=False)]
        fmt_row = lambda row: "  ".join(str(x).rjust(w) for x, w in zip(row, widths, strict=False))  # noqa: E731
        out = [fmt_row(header), fmt_row(["-" * w for w in widths])]
        out += [fmt_row(row) for row in lines]
    out += ["", footer]
    return "\n".join(out) + "\n"
