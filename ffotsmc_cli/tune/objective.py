"""What a trial is scored by: MAE of eq. (37), over rows, over Monte-Carlo draws.

* ``ratio`` (default): dimensionless. Each row's MAE over the MAE of the same row
  with the config's own gains (the gains every variant shares before tuning),
  combined as the geometric mean over the rows:

      score = exp( (1/R) sum_r ln( MAE_r / MAE_r,config ) ),

  so 1 is the config's gains, 0.5 halves the error on average, and a row in mm
  weighs as much as a row in degrees (the ratio of two MAEs of one row has no
  unit). The reference runs once per draw before the first trial; a config whose
  own gains do not complete is refused for this objective;
* weighted (``mae:1,chattering:0.5``, or one metric's name): the same ratio for
  every metric named (``analysis/metrics.py``: the chattering index, effort, ...),
  each the geometric mean over its rows, combined by the weighted geometric mean

      score = exp( sum_m w_m (1/R_m) sum_r ln(Q_m,r / Q_m,r,config) / sum_m w_m ),

  so a lower error and a quieter torque trade at the weights, in no unit. A row
  where the config's gains give no positive finite value (a settling time that does
  not apply) is left out of that metric's mean;
* ``mean``: the mean over the rows of the MAE table (joints in deg, or mm for a
  prismatic joint, then x, y, z in mm where the plant has them): rows in degrees
  and in millimetres are added as numbers;
* a row name (``joint1``, ``z``): that row alone;
* robust (``--sweep FILE --draws K``): the run is repeated on K draws of the sweep
  file's random axes (its ``[set]`` too), the same K draws, paired, for every
  trial and every variant; the score is the mean (``--robust mean``) or the 90th
  percentile (``--robust p90``) over the draws of the per-draw score above.

A run that does not complete (diverged, crashed, safety stop) makes the trial
fail: it is not scored. A trial is one or more sweep ``Task``s, run by the
sweep's executors (``sweep/runner.py``), so a trial's row is the same whichever
machine ran it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ffotsmc_cli.config.overrides import Override
from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.sweep.runner import Task

ROBUST = ("mean", "p90")
#: The objectives that are not one row's MAE.
OBJECTIVES = ("ratio", "mean")


@dataclass(frozen=True)
class Objective:
    """How rows become one number, and on which draws."""

    row: str = "ratio"
    robust: str = "mean"
    #: Each draw's overrides (a sweep's fixed keys, random axes and perturbation.seed);
    #: one empty draw for the plain objective.
    draws: tuple[tuple[Override, ...], ...] = ((),)
    #: Where the draws came from (for the report), e.g. "sweeps/siso-montecarlo, 8 draws".
    source: str = ""
    #: ``ratio``: the metrics and their weights (the MAE alone by default).
    weights: tuple[tuple[str, float], ...] = (("mae", 1.0),)
    #: ``ratio``: each draw's metric -> row -> value with the config's own gains
    #: (``run_study`` fills it).
    reference: tuple[dict[str, dict[str, float]], ...] | None = None

    @property
    def is_robust(self) -> bool:
        return len(self.draws) > 1 or bool(self.source)

    def describe(self) -> str:
        ratio = "geometric mean over rows of MAE / the config's gains' MAE (1 = the config's gains)"
        if self.weights != (("mae", 1.0),):
            named = ", ".join(f"{m} x{w:g}" for m, w in self.weights)
            ratio = (
                f"weighted geometric mean ({named}) of each metric's ratio to the config's gains' (1 = them)"
            )
        rows = {"mean": "mean MAE over rows (deg/mm)", "ratio": ratio}.get(self.row, f"MAE of {self.row}")
        if not self.is_robust:
            return rows
        agg = "mean" if self.robust == "mean" else "90th percentile"
        return f"{agg} over {len(self.draws)} draws ({self.source}) of the {rows}"

    @property
    def metrics(self) -> tuple[str, ...]:
        """The metrics a run must record for this objective besides the MAE and peak."""
        if self.row != "ratio":
            return ()
        return tuple(m for m, _ in self.weights if m not in ("mae", "peak"))

    def score_run(self, run: dict[str, Any], draw: int = 0) -> float:
        """One run's score from its results row (``sweep.runner.run_task``)."""
        if self.row == "ratio":
            return self._ratio(quantities(run), draw)
        return self.score_row(run["mae"], draw)

    def score_row(self, mae: dict[str, float], draw: int = 0) -> float:
        """One run's score from its MAE rows (draw ``draw``); NaN if a row is missing or
        not finite."""
        if self.row == "ratio":
            return self._ratio({"mae": mae}, draw)
        if self.row == "mean":
            vals = list(mae.values())
            return float(np.mean(vals)) if vals and all(math.isfinite(v) for v in vals) else math.nan
        v = mae.get(self.row)
        if v is None:
            raise ConfigError(f"--objective: no row {self.row!r}; this plant's rows are {', '.join(mae)}")
        return float(v)

    def _ratio(self, q: dict[str, dict[str, Any]], draw: int) -> float:
        if self.reference is None:
            raise RuntimeError("the ratio objective is scored after its reference runs")
        ref = self.reference[draw]
        terms, total = [], 0.0
        for m, w in self.weights:
            logs = []
            for r, v0 in ref.get(m, {}).items():  # the reference's row order: fixed
                if v0 is None or not (math.isfinite(v0) and v0 > 0):
                    continue  # does not apply with the config's gains: left out
                v = q.get(m, {}).get(r)
                if v is None or not (math.isfinite(v) and v > 0):
                    return math.nan
                logs.append(math.log(v / v0))
            if not logs:
                return math.nan
            terms.append(w * (math.fsum(logs) / len(logs)))
            total += w
        return math.exp(math.fsum(terms) / total)

    def aggregate(self, scores: Sequence[float]) -> float:
        if self.robust == "p90":
            return float(np.percentile(scores, 90))
        return float(np.mean(scores))

    def tasks(
        self, base: str, variant: str, fixed: Sequence[Override], tuned: Sequence[Override], name: str
    ) -> list[Task]:
        """The runs of one trial: base + --set + tuned values + each draw's overrides."""
        return [
            Task(d, variant, _seed(ovs), base, (*fixed, *tuned, *ovs), None, name, self.metrics)
            for d, ovs in enumerate(self.draws)
        ]


def _seed(ovs: Sequence[Override]) -> int:
    for o in ovs:
        if o.key == "perturbation.seed":
            return int(o.value)
    return 0


def robust_draws(sweep_path: str, draws: int, space_keys: Sequence[str]) -> tuple[tuple[Override, ...], ...]:
    """K draws of a sweep file's random axes (with its [set]); a grid axis is refused,
    as is a key both swept and tuned (the draw would overwrite the trial's value)."""
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.sweep.spec import load_sweep

    sweep = load_sweep(resolve_config(sweep_path))
    if sweep.grid:
        raise ConfigError(
            f"--sweep: {sweep.path}: grid axis {sweep.grid[0].key[0]!r}; robust tuning draws random axes only"
        )
    if not sweep.random:
        raise ConfigError(f"--sweep: {sweep.path}: no random axis to draw")
    swept = {k for a in sweep.random for k in a.key} | {o.key for o in sweep.fixed}
    both = sorted(swept & set(space_keys))
    if both:
        raise ConfigError(f"--sweep: {both[0]} is both swept and tuned")
    points = dataclasses.replace(sweep, samples=draws).points()
    return tuple(p.overrides for p in points)


def quantities(run: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """metric -> row -> value of a results row: the MAE, the peak error and what the run
    recorded besides ("inf" for a settling time never reached)."""
    out: dict[str, dict[str, Any]] = {"mae": run.get("mae", {}), "peak": run.get("max_error", {})}
    for m, rows in (run.get("metrics") or {}).items():
        out[m] = {r: (math.inf if v == "inf" else v) for r, v in rows.items()}
    return out


def parse_objective(objective: str, robust: str) -> tuple[str, str, tuple[tuple[str, float], ...]]:
    """(row or "ratio"/"mean", robust, the ratio's weights) of ``--objective``: ``ratio``,
    ``mean``, a row name, a metric's name, or ``METRIC:WEIGHT,...``."""
    from ffotsmc_cli.analysis.metrics import METRICS

    row = objective.strip()
    if not row:
        raise ConfigError("--objective: expected 'ratio', 'mean' or a row name (joint1, x, ...)")
    if robust not in ROBUST:
        raise ConfigError(f"--robust: expected mean or p90, got {robust!r}")
    if row in OBJECTIVES:
        return row, robust, (("mae", 1.0),)
    if ":" not in row and row not in METRICS:
        return row, robust, (("mae", 1.0),)  # one row of the MAE table
    weights: dict[str, float] = {}
    for part in row.split(","):
        name, _, w = part.strip().partition(":")
        name = name.strip()
        if name not in METRICS:
            raise ConfigError(f"--objective: {name!r} is no metric; expected {', '.join(METRICS)}")
        try:
            weight = float(w) if w.strip() else 1.0
        except ValueError:
            raise ConfigError(f"--objective: weight of {name}: expected a number, got {w!r}") from None
        if not (math.isfinite(weight) and weight > 0):
            raise ConfigError(f"--objective: weight of {name}: expected a positive number, got {w!r}")
        if name in weights:
            raise ConfigError(f"--objective: {name} named twice")
        weights[name] = weight
    return "ratio", robust, tuple(weights.items())


def rows_score(rows: Sequence[dict[str, Any]], objective: Objective) -> tuple[float | None, str]:
    """All of a trial's rows -> (score, "") or (None, why it failed)."""
    scores = []
    for d, r in enumerate(rows):
        if r.get("status") != "completed":
            return None, f"draw {d}: {r.get('status')}: {r.get('reason', '')}".rstrip(": ")
        s = objective.score_run(r, d)
        if not math.isfinite(s):
            return None, f"draw {d}: MAE not finite"
        scores.append(s)
    return objective.aggregate(scores), ""
