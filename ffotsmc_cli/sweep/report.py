"""``ffotsmc sweep report``: where the ranking holds, with intervals, from a results file.

Statistics (``analysis/stats.py``). A run that did not complete for a reason that
is the controller's (status "diverged" or "safety_stop") is counted, per variant,
and takes part in every paired comparison as a loss: it ranks behind every
completed run. Runs that crashed or failed for other reasons (a config error, a
worker lost) are counted but left out, as are points a resumed sweep has not run.

* per variant and row: the median MAE and a 95 % bootstrap interval of it
  (``scipy.stats.bootstrap``, percentile method, 2000 resamples, seeded), over the
  variant's completed runs, and the same over the common set, the points at
  which every variant completed, so that the medians compare the same points;
* per pair of variants and row: the win rate of the first over the points where
  both were run, a run that did not complete losing its pairing (a point where
  neither completed is not counted), with a 95 % Wilson interval; and, over the
  points where both completed (paired runs: same point, same random numbers),
  the paired MAE ratio as a geometric mean with a 95 % bootstrap interval;
* the share of points at which the paper's full ranking (Table 2's order,
  ``PAPER_ORDER``) holds on each row, and on every row at once, a run that did
  not complete ranking last, with a 95 % Wilson interval. On a grid sweep (grid
  axes only, one sample per cell) this is a share of the designed cells: it is set
  by the chosen ranges and spacing, not a sampling estimate, so its interval is
  only what it would be if the cells were a random sample.

Any metric a sweep recorded (``[sweep] metrics``: chattering, effort, settling,
...; ``analysis/metrics.py``) can take the MAE's place (``--metric``), with the same
statistics; a run whose value is missing or not finite (a settling time never
reached) counts on that row as a run that did not complete.

On a sweep with random numeric axes, each variant also gets the Spearman rank
correlation of its per-run quantity (the geometric mean over the rows: unit-free)
with each drawn value, over its completed runs, with the 95 % interval of
Bonett and Wright (2000, Psychometrika 65(1)): tanh(atanh(rho) -+ 1.96
sqrt((1 + rho^2 / 2) / (n - 3))). It says which drawn value the quantity follows
(the reaching law's gains against chattering, for example), not why.

A 2-D grid also gets a map of the winner and of the FFOTSMCSPO / TSMCSPO ratio
(``--plot``); other sweeps get the per-variant distributions.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ffotsmc_cli.analysis.mae import CARTESIAN_ROWS
from ffotsmc_cli.analysis.stats import (
    CONFIDENCE,
    RESAMPLES,
    bootstrap_interval,
    common_set,
    order_holds,
    paired_wins,
    wilson_interval,
)
from ffotsmc_cli.control.controller import PAPER_ORDER
from ffotsmc_cli.sweep.store import ResultStore

__all__ = ["CONFIDENCE", "RESAMPLES", "Report", "build_report", "plot_report", "render_report"]

#: Statuses of a run that did not complete because of the controller: it loses its pairing.
LOSSES = ("diverged", "safety_stop")


@dataclass
class Report:
    name: str
    variants: list[str]
    rows: list[str]
    units: dict[str, str]
    n_points: int
    #: variant -> status -> count
    counts: dict[str, dict[str, int]]
    #: variant -> row -> (n, median, low, high), over the variant's completed runs
    medians: dict[str, dict[str, tuple[int, float, float, float]]]
    #: (a, b) -> row -> (n, win rate of a, ratio, low, high); n counts the points of
    #: the win rate, the ratio is over the points where both completed
    pairs: dict[tuple[str, str], dict[str, tuple[int, float, float, float, float]]]
    #: row (or "all rows") -> (points counted, share where the paper's order holds)
    ranking: dict[str, tuple[int, float]]
    paper_order: list[str]
    notes: list[str] = field(default_factory=list)
    #: variant -> row -> (n, median, low, high) over the common set (every variant completed)
    common_medians: dict[str, dict[str, tuple[int, float, float, float]]] = field(default_factory=dict)
    #: (a, b) -> row -> (wins, counted, neither completed, Wilson low, Wilson high, n both completed)
    wins: dict[tuple[str, str], dict[str, tuple[int, int, int, float, float, int]]] = field(
        default_factory=dict
    )
    #: row (or "all rows") -> (points where the order holds, points counted, Wilson low, high)
    ranking_ci: dict[str, tuple[int, int, float, float]] = field(default_factory=dict)
    #: variant -> runs that did not complete (diverged, safety stop): losses in every pairing
    losses: dict[str, int] = field(default_factory=dict)
    #: "share of designed cells" on a grid sweep, else "share of points"
    share_label: str = "share of points"
    #: (when, provenance) of the machine that wrote the results: "created", then one
    #: entry per resume on a machine that differed (logs/provenance.py)
    machines: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    #: A grid sweep: its swept keys, and per point (its values, variant -> the MAE,
    #: geometric mean over rows if several; None: did not complete; absent: no result)
    grid_keys: list[str] = field(default_factory=list)
    grid: list[tuple[dict[str, Any], dict[str, float | None]]] = field(default_factory=list)
    #: The quantity reported: "mae" or another metric of ``analysis/metrics.py``.
    metric: str = "mae"
    #: variant -> drawn value -> (n, Spearman rho, low, high): random numeric axes only
    correlations: dict[str, dict[str, tuple[int, float, float, float]]] = field(default_factory=dict)

    @property
    def quantity(self) -> str:
        return "MAE" if self.metric == "mae" else self.metric


def metric_runs(store: ResultStore, metric: str = "mae") -> list[dict[str, Any]]:
    """The store's runs with ``metric``'s values in the place of the MAE (module
    docstring); ValueError (one line) for a metric the sweep did not record."""
    runs = store.runs()
    if metric == "mae":
        return runs
    from ffotsmc_cli.analysis.metrics import METRICS

    if metric not in METRICS:
        raise ValueError(f"--metric: expected one of {', '.join(METRICS)}, got {metric!r}")
    recorded = json.loads(store.meta().get("metrics", "[]") or "[]")
    if metric == "peak":
        return [r | {"mae": r["max_error"]} for r in runs]
    if metric not in recorded:
        have = ", ".join(["mae", "peak", *recorded])
        raise ValueError(
            f"--metric: this sweep did not record {metric} (it has {have}); "
            f"add it to [sweep] metrics and run the sweep again"
        )
    out = []
    for r in runs:
        vals = r.get("metrics", {}).get(metric, {})
        out.append(r | {"mae": {k: (math.nan if v is None else v) for k, v in vals.items()}})
    return out


def _ordered_rows(names: set[str]) -> list[str]:
    joints = sorted((r for r in names if r.startswith("joint")), key=lambda r: int(r[5:]))
    return joints + [r for r in CARTESIAN_ROWS if r in names]


def _median_ci(vals: np.ndarray, seed: int) -> tuple[int, float, float, float]:
    med = float(np.median(vals)) if vals.size else math.nan
    lo, hi = bootstrap_interval(vals, np.median, seed)
    return int(vals.size), med, lo, hi


def _is_grid(meta: dict[str, str]) -> bool:
    grid = json.loads(meta.get("grid_axes", "[]"))
    random = json.loads(meta.get("random_axes", "[]"))
    return bool(grid) and not random and int(meta.get("samples", "1")) == 1


def build_report(store: ResultStore, metric: str = "mae") -> Report:
    from ffotsmc_cli.analysis.metrics import units as metric_units

    meta = store.meta()
    variants: list[str] = json.loads(meta["variants"])
    runs = metric_runs(store, metric)
    n_points = len(store.points())
    rows = _ordered_rows({r for run in runs for r in run["mae"]})
    joints = [r for r in rows if r.startswith("joint")]
    units = {r: "deg" if r.startswith("joint") else "mm" for r in rows}
    if metric != "mae":
        units.update(metric_units(metric, [True] * len(joints), any(r in CARTESIAN_ROWS for r in rows)))
    counts: dict[str, dict[str, int]] = {v: {} for v in variants}
    mae: dict[str, dict[int, dict[str, float]]] = {v: {} for v in variants}
    #: variant -> points where the run did not complete (a loss in every pairing)
    lost: dict[str, set[int]] = {v: set() for v in variants}
    for run in runs:
        v = run["variant"]
        counts.setdefault(v, {})
        counts[v][run["status"]] = counts[v].get(run["status"], 0) + 1
        if run["status"] == "completed":
            mae.setdefault(v, {})[run["point"]] = run["mae"]
        elif run["status"] in LOSSES:
            lost.setdefault(v, set()).add(run["point"])

    def row_values(v: str, r: str) -> dict[int, float | None]:
        """point -> the row's MAE (completed), None (did not complete); absent: not counted."""
        out: dict[int, float | None] = {p: None for p in lost.get(v, ())}
        for p, m in mae.get(v, {}).items():
            x = m.get(r, math.nan)
            out[p] = x if math.isfinite(x) else None
        return out

    values = {v: {r: row_values(v, r) for r in rows} for v in variants}
    medians: dict[str, dict[str, tuple[int, float, float, float]]] = {}
    common_medians: dict[str, dict[str, tuple[int, float, float, float]]] = {}
    common = common_set({v: {p: 0.0 for p in mae[v]} for v in variants})
    for i, v in enumerate(variants):
        medians[v], common_medians[v] = {}, {}
        for j, r in enumerate(rows):
            per = values[v][r]
            vals = np.array([x for x in per.values() if x is not None])
            medians[v][r] = _median_ci(vals, 1000 * i + j)
            cvals = np.array([per[p] for p in common if per.get(p) is not None])
            common_medians[v][r] = _median_ci(cvals, 500_000 + 1000 * i + j)
    pairs: dict[tuple[str, str], dict[str, tuple[int, float, float, float, float]]] = {}
    wins: dict[tuple[str, str], dict[str, tuple[int, int, int, float, float, int]]] = {}
    for ia, a in enumerate(variants):
        for b in variants[ia + 1 :]:
            both = sorted(set(mae[a]) & set(mae[b]))
            pairs[(a, b)], wins[(a, b)] = {}, {}
            for j, r in enumerate(rows):
                va, vb = values[a][r], values[b][r]
                k, n, neither = paired_wins(va, vb, sorted(set(va) | set(vb)))
                wlo, whi = wilson_interval(k, n)
                xa = np.array([mae[a][p].get(r, math.nan) for p in both])
                xb = np.array([mae[b][p].get(r, math.nan) for p in both])
                ok = np.isfinite(xa) & np.isfinite(xb) & (xa > 0) & (xb > 0)
                xa, xb = xa[ok], xb[ok]
                rate = k / n if n else math.nan
                wins[(a, b)][r] = (k, n, neither, wlo, whi, int(xa.size))
                if not xa.size:
                    pairs[(a, b)][r] = (n, rate, math.nan, math.nan, math.nan)
                    continue
                # math.log/exp (the C library's), not numpy's SIMD loops, which round
                # differently on AVX-512 CPUs (docs/reproducibility.md)
                logr = np.array([math.log(q) for q in (xa / xb).tolist()])
                lo, hi = bootstrap_interval(logr, np.mean, 7919 * ia + j)
                pairs[(a, b)][r] = (
                    n,
                    rate,
                    math.exp(float(np.mean(logr))),
                    math.exp(lo),
                    math.exp(hi),
                )
    order = [v for v in PAPER_ORDER if v in variants]
    ranking: dict[str, tuple[int, float]] = {}
    ranking_ci: dict[str, tuple[int, int, float, float]] = {}
    if len(order) >= 2:
        # Points where every variant of the order has a result (completed or a loss).
        judged = sorted(set.intersection(*(set(mae[v]) | lost.get(v, set()) for v in order)))
        holds_all = dict.fromkeys(judged, True)
        for r in [*rows, "all rows"]:
            if r == "all rows":
                held = [p for p in judged if holds_all[p]]
            else:
                held = [p for p in judged if order_holds([values[v][r].get(p) for v in order])]
                held_set = set(held)
                for p in judged:
                    holds_all[p] = holds_all[p] and p in held_set
            n, k = len(judged), len(held)
            ranking[r] = (n, k / n if n else math.nan)
            ranking_ci[r] = (k, n, *wilson_interval(k, n))
    notes = []
    missing = n_points * len(variants) - len(runs)
    if missing:
        notes.append(f"{missing} of {n_points * len(variants)} runs have no result yet (resume the sweep)")
    losses = {v: len(lost.get(v, ())) for v in variants}
    if any(losses.values()):
        notes.append(
            f"{sum(losses.values())} runs did not complete ("
            + ", ".join(f"{v} {k}" for v, k in losses.items() if k)
            + "): each loses its paired comparisons and ranks last at its point"
        )
    grid_keys: list[str] = []
    grid: list[tuple[dict[str, Any], dict[str, float | None]]] = []
    if _is_grid(meta):
        pts = {p["point"]: p["params"] for p in store.points()}
        grid_keys = list(next(iter(pts.values())).keys()) if pts else []
        score = {(run["point"], run["variant"]): run for run in runs}
        for p, params in sorted(pts.items()):
            cells: dict[str, float | None] = {}
            for v in variants:
                run = score.get((p, v))
                if run is not None:
                    cells[v] = _score(run["mae"], rows, None) if run["status"] == "completed" else None
            grid.append((params, cells))
    return Report(
        meta.get("name", "?"),
        variants,
        rows,
        units,
        n_points,
        counts,
        medians,
        pairs,
        ranking,
        order,
        notes,
        common_medians=common_medians,
        wins=wins,
        ranking_ci=ranking_ci,
        losses=losses,
        share_label="share of designed cells" if _is_grid(meta) else "share of points",
        machines=_machines(meta),
        grid_keys=grid_keys,
        grid=grid,
        metric=metric,
        correlations=_correlations(store, meta, runs, variants, rows),
    )


def _ranks(xs: list[float]) -> list[float]:
    """Ranks 1..n, ties given their mean rank."""
    order = sorted(range(len(xs)), key=lambda i: xs[i])
    out = [0.0] * len(xs)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and xs[order[j + 1]] == xs[order[i]]:
            j += 1
        for k in range(i, j + 1):
            out[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return out


def spearman(xs: list[float], ys: list[float]) -> tuple[int, float, float, float]:
    """(n, rho, low, high): Spearman's rank correlation (Pearson's on the ranks, in plain
    sums) with the Bonett-Wright 95 % interval (module docstring); NaN below n = 4 or
    for a constant series."""
    n = len(xs)
    if n < 4:
        return n, math.nan, math.nan, math.nan
    rx, ry = _ranks(xs), _ranks(ys)
    mx, my = math.fsum(rx) / n, math.fsum(ry) / n
    sxy = math.fsum((a - mx) * (b - my) for a, b in zip(rx, ry, strict=True))
    sxx = math.fsum((a - mx) ** 2 for a in rx)
    syy = math.fsum((b - my) ** 2 for b in ry)
    if sxx == 0 or syy == 0:
        return n, math.nan, math.nan, math.nan
    rho = sxy / math.sqrt(sxx * syy)
    if abs(rho) >= 1.0:
        return n, rho, rho, rho
    z, se = math.atanh(rho), math.sqrt((1 + rho * rho / 2) / (n - 3))
    q = 1.959963984540054  # the normal's 97.5 % quantile
    return n, rho, math.tanh(z - q * se), math.tanh(z + q * se)


def _correlations(
    store: ResultStore, meta: dict[str, str], runs: list[dict], variants: list[str], rows: list[str]
) -> dict[str, dict[str, tuple[int, float, float, float]]]:
    random_axes = json.loads(meta.get("random_axes", "[]"))
    if not random_axes:
        return {}
    params = {p["point"]: p["params"] for p in store.points()}
    labels = [k for k in dict.fromkeys(k for ps in params.values() for k in ps)]
    labels = [
        k
        for k in labels
        if any(k.split(" (")[0] in ks or k.split(" (")[0] == ",".join(ks) for ks in random_axes)
        and all(
            isinstance(ps.get(k), (int, float)) and not isinstance(ps.get(k), bool) for ps in params.values()
        )
    ]
    out: dict[str, dict[str, tuple[int, float, float, float]]] = {}
    for v in variants:
        done = [r for r in runs if r["variant"] == v and r["status"] == "completed"]
        scored = [(params[r["point"]], _score(r["mae"], rows, None)) for r in done]
        scored = [(p, s) for p, s in scored if math.isfinite(s)]
        out[v] = {k: spearman([float(p[k]) for p, _ in scored], [s for _, s in scored]) for k in labels}
    return out


def _machines(meta: dict[str, str]) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for key in sorted(k for k in meta if k == "provenance" or k.startswith("provenance_resumed_")):
        try:
            prov = json.loads(meta[key])
        except ValueError:
            continue
        if isinstance(prov, dict):
            out.append(
                ("created" if key == "provenance" else key.replace("provenance_", "").replace("_", " "), prov)
            )
    return out


# --- rendering --------------------------------------------------------------------------


def _cell(cells: dict[str, float | None], variant: str) -> str:
    """A grid cell's MAE: a number, "failed" (did not complete) or "-" (no result yet)."""
    if variant not in cells:
        return "-"
    x = cells[variant]
    return "failed" if x is None else _g(x)


def _value(v: Any) -> str:
    """A swept value as a table cell: a number in %g, anything else as TOML would write it."""
    if isinstance(v, float):
        return f"{v:g}"
    return json.dumps(v) if not isinstance(v, str) else v


def _g(v: float) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3e}"


def _share(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.0f} %"


def _share_ci(k: int, n: int, lo: float, hi: float) -> str:
    """ "k/n = 62 % [45, 76]": a share with its 95 % Wilson interval."""
    if not n:
        return "-"
    return f"{k}/{n} = {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"


def render_report(rep: Report, fmt: str) -> str:
    if fmt == "json":
        return json.dumps(_as_json(rep), indent=2) + "\n"
    if fmt == "csv":
        return _as_csv(rep)
    md = fmt == "markdown"
    out: list[str] = []

    def table(head: list[str], body: list[list[str]]) -> None:
        if md:
            out.append("| " + " | ".join(head) + " |")
            out.append("|" + "|".join("---" for _ in head) + "|")
            out.extend("| " + " | ".join(r) + " |" for r in body)
        else:
            widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
            out.append("  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
            out.extend("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in body)
        out.append("")

    title = f"Sweep {rep.name}: {rep.n_points} points x {len(rep.variants)} variants"
    out += [f"## {title}" if md else title, ""]
    out.append("Runs per variant:" if not md else "**Runs per variant**")
    out.append("")
    statuses = sorted({s for c in rep.counts.values() for s in c})
    table(
        ["variant", *statuses],
        [[v, *(str(rep.counts.get(v, {}).get(s, 0)) for s in statuses)] for v in rep.variants],
    )

    def heading(text: str) -> None:
        out.append(f"**{text}**" if md else f"{text}:")
        out.append("")

    lost = sum(rep.losses.values())
    out.append(
        f"{lost} runs did not complete (diverged or stopped for safety); each loses its paired "
        "comparisons and ranks last at its point. Medians are over completed runs."
        if lost
        else "Every run that has a result completed."
    )
    out.append("")

    def median_table(medians: dict[str, dict[str, tuple[int, float, float, float]]]) -> None:
        body = []
        for r in rep.rows:
            cells = [f"{r} ({rep.units[r]})"]
            for v in rep.variants:
                n, med, lo, hi = medians[v][r]
                cells.append(f"{_g(med)} [{_g(lo)}, {_g(hi)}] ({n})")
            body.append(cells)
        table(["row", *rep.variants], body)

    if rep.machines:
        from ffotsmc_cli.analysis.info import provenance_rows

        for when, prov in rep.machines:
            heading(f"Machine ({when})")
            table(["item", "value"], [[k, v] for k, v in provenance_rows(prov)])
    else:
        out += ["Machine: not recorded (a results file from an older version)", ""]
    if rep.grid:
        what = "geometric mean over rows"
        if len(rep.rows) == 1:
            what = f"{rep.rows[0]} ({rep.units[rep.rows[0]]})"
        heading(
            f"{rep.quantity} against the swept values, one run per cell ({what}; failed: did not complete)"
        )
        table(
            [*rep.grid_keys, *rep.variants],
            [
                [_value(params.get(k)) for k in rep.grid_keys] + [_cell(cells, v) for v in rep.variants]
                for params, cells in rep.grid
            ],
        )
    over = "the grid's cells (designed, not random draws)" if rep.grid else "each variant's completed runs"
    heading(f"Median {rep.quantity} [95 % bootstrap interval] over {over} (n)")
    median_table(rep.medians)
    n_common = next((m[r][0] for m in rep.common_medians.values() for r in rep.rows), 0)
    heading(
        f"Median {rep.quantity} [95 % bootstrap interval] on the common set: the {n_common} points "
        "where every variant completed (n)"
    )
    median_table(rep.common_medians)
    if rep.ranking:
        heading(
            f"Where the paper's order holds ({' < '.join(rep.paper_order)}), as a {rep.share_label} "
            "[95 % Wilson interval]; a run that did not complete ranks last"
        )
        table(
            ["row", rep.share_label],
            [[r, _share_ci(*rep.ranking_ci[r])] for r in rep.ranking],
        )
        if rep.share_label == "share of designed cells":
            out.append(
                "(The cells are designed, not sampled: the share is set by the chosen ranges and "
                "spacing, and its interval is only what it would be if they were a random sample.)"
            )
            out.append("")
    unit = "designed cells" if rep.share_label == "share of designed cells" else "points"
    heading(
        f"Paired comparison: A wins, as a share of {unit} [95 % Wilson interval] (a run that did not "
        "complete loses; points where neither completed not counted), and the geometric-mean "
        f"{rep.quantity} "
        "ratio A/B [95 % bootstrap interval] where both completed (n)"
    )
    body = []
    for (a, b), per_row in rep.pairs.items():
        for r in rep.rows:
            n, win, ratio, lo, hi = per_row[r]
            k, counted, neither, wlo, whi, n_both = rep.wins[(a, b)][r]
            both = f"{_g(ratio)} [{_g(lo)}, {_g(hi)}] ({n_both})"
            body.append([a, b, r, str(n), _share_ci(k, counted, wlo, whi), both])
    table(["A", "B", "row", "n", "A wins", "ratio A/B"], body)
    if any(rep.correlations.values()):
        heading(
            f"Spearman rank correlation of the run's {rep.quantity} (geometric mean over rows) with each "
            "drawn value [95 % Bonett-Wright interval], over each variant's completed runs (n)"
        )
        keys = list(next(c for c in rep.correlations.values() if c))
        table(
            ["variant", *keys],
            [
                [v, *(_rho(*rep.correlations[v][k]) if k in rep.correlations[v] else "-" for k in keys)]
                for v in rep.variants
                if rep.correlations.get(v)
            ],
        )
    out.extend(f"note: {n}" for n in rep.notes)
    return "\n".join(out).rstrip() + "\n"


def _rho(n: int, rho: float, lo: float, hi: float) -> str:
    return "-" if not math.isfinite(rho) else f"{rho:+.2f} [{lo:+.2f}, {hi:+.2f}] ({n})"


def _as_json(rep: Report) -> dict[str, Any]:
    def num(v: float) -> float | None:
        return v if math.isfinite(v) else None

    out = {
        "name": rep.name,
        "points": rep.n_points,
        "variants": rep.variants,
        "metric": rep.metric,
        "spearman": {
            v: {k: {"n": n, "rho": num(r), "ci95": [num(lo), num(hi)]} for k, (n, r, lo, hi) in c.items()}
            for v, c in rep.correlations.items()
        },
        "units": rep.units,
        "counts": rep.counts,
        "median_mae": {
            v: {
                r: {"n": n, "median": num(m), "ci95": [num(lo), num(hi)]}
                for r, (n, m, lo, hi) in rows.items()
            }
            for v, rows in rep.medians.items()
        },
        "pairs": [
            {
                "a": a,
                "b": b,
                "row": r,
                "n": n,
                "win_rate_a": num(w),
                "ratio_a_b": num(q),
                "ci95": [num(lo), num(hi)],
            }
            for (a, b), rows in rep.pairs.items()
            for r, (n, w, q, lo, hi) in rows.items()
        ],
        "median_mae_common_set": {
            v: {
                r: {"n": n, "median": num(m), "ci95": [num(lo), num(hi)]}
                for r, (n, m, lo, hi) in rows.items()
            }
            for v, rows in rep.common_medians.items()
        },
        "wins": [
            {
                "a": a,
                "b": b,
                "row": r,
                "wins_a": k,
                "counted": n,
                "neither_completed": neither,
                "wilson95": [num(lo), num(hi)],
                "both_completed": n_both,
            }
            for (a, b), rows in rep.wins.items()
            for r, (k, n, neither, lo, hi, n_both) in rows.items()
        ],
        "did_not_complete": rep.losses,
        "machines": [{"when": when, "provenance": prov} for when, prov in rep.machines],
        "paper_order": rep.paper_order,
        "share_kind": rep.share_label,
        "ranking_holds": {
            r: {
                "points": n,
                "share": num(s),
                "holds": rep.ranking_ci[r][0],
                "wilson95": [num(rep.ranking_ci[r][2]), num(rep.ranking_ci[r][3])],
            }
            for r, (n, s) in rep.ranking.items()
        },
        "notes": rep.notes,
    }
    if rep.grid:
        out["grid"] = [
            {"values": params, "mae": {v: (None if x is None else num(x)) for v, x in cells.items()}}
            for params, cells in rep.grid
        ]
    return out


def _as_csv(rep: Report) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["kind", "variant", "other", "row", "unit", "n", "value", "ci95_low", "ci95_high"])
    for v, rows in rep.medians.items():
        for r, (n, m, lo, hi) in rows.items():
            w.writerow(["median_mae", v, "", r, rep.units[r], n, m, lo, hi])
    for v, rows in rep.common_medians.items():
        for r, (n, m, lo, hi) in rows.items():
            w.writerow(["median_mae_common_set", v, "", r, rep.units[r], n, m, lo, hi])
    for (a, b), rows in rep.pairs.items():
        for r, (n, win, q, lo, hi) in rows.items():
            _k, _n, _neither, wlo, whi, n_both = rep.wins[(a, b)][r]
            w.writerow(["win_rate", a, b, r, "", n, win, wlo, whi])
            w.writerow(["mae_ratio", a, b, r, "", n_both, q, lo, hi])
    for r, (n, s) in rep.ranking.items():
        _k, _n, lo, hi = rep.ranking_ci[r]
        w.writerow(["paper_order_holds", "", "", r, rep.share_label, n, s, lo, hi])
    for v, c in rep.counts.items():
        for status, k in c.items():
            w.writerow([f"runs_{status}", v, "", "", "", k, "", "", ""])
    return buf.getvalue()


# --- plots ---------------------------------------------------------------------------------


def plot_report(
    store: ResultStore, path: str | Path, row: str | None = None, force: bool = False, metric: str = "mae"
) -> None:
    """A 2-D grid: winner map and FFOTSMCSPO / TSMCSPO ratio; else per-variant distributions.
    An existing picture is never replaced unless ``force`` (FileExistsError)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = store.meta()
    variants: list[str] = json.loads(meta["variants"])
    grid_axes = json.loads(meta.get("grid_axes", "[]"))
    runs = [r for r in metric_runs(store, metric) if r["status"] == "completed"]
    rows = _ordered_rows({k for r in runs for k in r["mae"]})
    if row is not None and row not in rows:
        raise ValueError(f"--row: {row!r} is not a row of this sweep ({', '.join(rows)})")
    quantity = "MAE" if metric == "mae" else metric
    if len(grid_axes) == 2 and int(meta.get("samples", "1")) == 1:
        fig = _grid_maps(plt, store, runs, variants, rows, row, grid_axes)
    elif _is_grid(meta):
        fig = _grid_lines(plt, store, runs, variants, rows, row, meta.get("name", ""), quantity)
    else:
        shown = rows if row is None else [row]
        fig = _distributions(plt, runs, variants, shown, meta.get("name", ""), quantity)
    try:
        with open(path, "wb" if force else "xb") as fh:
            fig.savefig(fh, format="png", dpi=120)
    finally:
        plt.close(fig)


def _score(mae: dict[str, float], rows: list[str], row: str | None) -> float:
    """One number per run: the row's MAE, or the geometric mean over rows (unit-free
    when compared between variants at one point)."""
    if row is not None:
        return mae.get(row, math.nan)
    vals = [mae.get(r, math.nan) for r in rows]
    if not all(math.isfinite(v) and v > 0 for v in vals):
        return math.nan
    return math.exp(float(np.mean([math.log(v) for v in vals])))


def _distributions(
    plt: Any, runs: list[dict], variants: list[str], rows: list[str], name: str, quantity: str = "MAE"
) -> Any:
    ncol = min(len(rows), 5)
    nrow = math.ceil(len(rows) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.0 * nrow), squeeze=False)
    for ax, r in zip(axes.flat, rows, strict=False):
        data = [
            [x["mae"][r] for x in runs if x["variant"] == v and math.isfinite(x["mae"].get(r, math.nan))]
            for v in variants
        ]
        ax.boxplot([d if d else [math.nan] for d in data], showfliers=True)
        ax.set_xticks(
            range(1, len(variants) + 1), [v.replace("SPO", "") for v in variants], rotation=45, fontsize=7
        )
        ax.set_yscale("log")
        ax.set_title(f"{r} ({'deg' if r.startswith('joint') else 'mm'})", fontsize=9)
    for ax in list(axes.flat)[len(rows) :]:
        ax.set_visible(False)
    _title(fig, f"{quantity} per variant over the sweep {name}", 3.2 * ncol)
    return fig


def _title(fig: Any, text: str, width_in: float) -> None:
    """A figure title wrapped to the figure's width (a long sweep name is never clipped)."""
    import textwrap

    fig.suptitle(textwrap.fill(text, max(20, int(width_in * 12))), fontsize=10)
    fig.tight_layout()


def _grid_lines(
    plt: Any,
    store: ResultStore,
    runs: list[dict],
    variants: list[str],
    rows: list[str],
    row: str | None,
    name: str,
    quantity: str = "MAE",
) -> Any:
    """A grid of one swept key (or of keys swept together, or several axes not drawn as
    maps): the quantity of each variant against the cell, in the order of the points."""
    pts = {p["point"]: p["params"] for p in store.points()}
    order = sorted(pts)
    labels = [", ".join(_value(v) for v in pts[p].values()) for p in order]
    score = {(r["point"], r["variant"]): _score(r["mae"], rows, row) for r in runs}
    fig, ax = plt.subplots(figsize=(max(5.0, 0.5 * len(order) + 2), 3.6))
    for v in variants:
        ax.plot(range(len(order)), [score.get((p, v), math.nan) for p in order], marker="o", label=v)
    ax.set_yscale("log")
    ax.set_xticks(range(len(order)), labels, rotation=45 if len(order) > 6 else 0, fontsize=7)
    keys = ", ".join(next(iter(pts.values())).keys()) if pts else ""
    ax.set_xlabel(keys, fontsize=8)
    shown = row or (rows[0] if len(rows) == 1 else None)
    unit = ""
    if shown is not None and quantity == "MAE":
        unit = f" ({'deg' if shown.startswith('joint') else 'mm'})"
    ax.set_ylabel(f"{quantity} {shown or 'geometric mean over rows'}{unit}", fontsize=8)
    ax.legend(fontsize=7)
    _title(fig, f"{quantity} against the swept values, sweep {name}", fig.get_figwidth())
    return fig


def _grid_maps(
    plt: Any,
    store: ResultStore,
    runs: list[dict],
    variants: list[str],
    rows: list[str],
    row: str | None,
    grid_axes: list,
) -> Any:
    pts = {p["point"]: p["params"] for p in store.points()}
    labels = list(next(iter(pts.values())).keys()) if pts else ["a", "b"]
    xs = sorted({json.dumps(p[labels[0]]) for p in pts.values()}, key=lambda s: json.loads(s))
    ys = sorted({json.dumps(p[labels[1]]) for p in pts.values()}, key=lambda s: json.loads(s))
    score = {(r["point"], r["variant"]): _score(r["mae"], rows, row) for r in runs}
    winner = np.full((len(ys), len(xs)), np.nan)
    ratio = np.full((len(ys), len(xs)), np.nan)
    for p, params in pts.items():
        i, j = ys.index(json.dumps(params[labels[1]])), xs.index(json.dumps(params[labels[0]]))
        s = [score.get((p, v), math.nan) for v in variants]
        if any(math.isfinite(v) for v in s):
            winner[i, j] = int(np.nanargmin(s))
        ff, t = score.get((p, "FFOTSMCSPO"), math.nan), score.get((p, "TSMCSPO"), math.nan)
        if math.isfinite(ff) and math.isfinite(t) and t > 0:
            ratio[i, j] = ff / t
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    cmap = plt.get_cmap("tab10", len(variants))
    im = a1.imshow(winner, origin="lower", cmap=cmap, vmin=-0.5, vmax=len(variants) - 0.5, aspect="auto")
    cb = fig.colorbar(im, ax=a1, ticks=range(len(variants)))
    cb.ax.set_yticklabels(variants, fontsize=7)
    a1.set_title(f"best variant ({row or 'geometric mean over rows'})", fontsize=9)
    with np.errstate(divide="ignore", invalid="ignore"):
        im2 = a2.imshow(np.log10(ratio), origin="lower", cmap="coolwarm", vmin=-2, vmax=2, aspect="auto")
    fig.colorbar(im2, ax=a2, label="log10 FFOTSMCSPO / TSMCSPO")
    a2.set_title("FFOTSMCSPO / TSMCSPO MAE ratio (blue: FFOTSMCSPO better)", fontsize=9)
    for ax in (a1, a2):
        ax.set_xticks(range(len(xs)), [f"{json.loads(x):g}" for x in xs], fontsize=7)
        ax.set_yticks(range(len(ys)), [f"{json.loads(y):g}" for y in ys], fontsize=7)
        ax.set_xlabel(labels[0], fontsize=8)
        ax.set_ylabel(labels[1], fontsize=8)
    fig.tight_layout()
    return fig


def plot_versus(
    store: ResultStore,
    path: str | Path,
    metric: str,
    versus: str,
    row: str | None = None,
    force: bool = False,
) -> None:
    """Every completed run as a point: ``versus`` (x) against ``metric`` (y), on ``row``
    or the geometric mean over the rows both have (the joints, for a torque metric),
    log-log; one colour per variant and, on a sweep with grid axes, one marker per
    grid value (e.g. ``observer.enabled``): a trade-off such as accuracy against
    chattering, a cloud per controller over the sweep's draws."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = store.meta()
    variants: list[str] = json.loads(meta["variants"])
    grid_keys = [k for keys in json.loads(meta.get("grid_axes", "[]")) for k in keys[:1]]
    xs = {(r["point"], r["variant"]): r for r in metric_runs(store, versus) if r["status"] == "completed"}
    ys = {(r["point"], r["variant"]): r for r in metric_runs(store, metric) if r["status"] == "completed"}
    params = {p["point"]: p["params"] for p in store.points()}
    groups: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for key, ry in ys.items():
        rx = xs.get(key)
        if rx is None:
            continue
        both = [r for r in _ordered_rows(set(rx["mae"]) & set(ry["mae"]))]
        if row is not None and row not in both:
            raise ValueError(f"--row: {row!r} is not a row of both {versus} and {metric} ({', '.join(both)})")
        x, y = _score(rx["mae"], both, row), _score(ry["mae"], both, row)
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        where = ", ".join(f"{k}={params[key[0]].get(k)}" for k in grid_keys if k in params.get(key[0], {}))
        groups.setdefault((key[1], where), []).append((x, y))
    if not groups:
        raise ValueError(f"--versus: no completed run has both {versus} and {metric}")
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    cmap = plt.get_cmap("tab10")
    wheres = sorted({w for _, w in groups})
    markers = "os^Dv<>"
    for (v, w), pts in sorted(groups.items(), key=lambda kv: (variants.index(kv[0][0]), kv[0][1])):
        c = cmap(variants.index(v) % 10)
        m = markers[wheres.index(w) % len(markers)]
        filled = wheres.index(w) == 0
        ax.scatter(
            [p[0] for p in pts],
            [p[1] for p in pts],
            s=18,
            marker=m,
            facecolors=c if filled else "none",
            edgecolors=c,
            label=f"{v}" + (f" ({w})" if w else ""),
            alpha=0.8,
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    what = row or "geometric mean over rows"
    ax.set_xlabel(f"{'MAE' if versus == 'mae' else versus} ({what})", fontsize=8)
    ax.set_ylabel(f"{'MAE' if metric == 'mae' else metric} ({what})", fontsize=8)
    ax.set_title(f"{meta.get('name', '')}: each run a point", fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    try:
        with open(path, "wb" if force else "xb") as fh:
            fig.savefig(fh, format="png", dpi=120)
    finally:
        plt.close(fig)
