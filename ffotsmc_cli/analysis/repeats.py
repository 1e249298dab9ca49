"""The tables of a repeated comparison: per cell a median with its 95 % interval, per
row how often the paper's order holds and how often each variant is best.

Given N paired repeats (``run/repeats.py``) of every variant:

* a cell is the median of the variant's N values on that row, with the
  distribution-free interval of the median (``analysis/stats.py``,
  :func:`~ffotsmc_cli.analysis.stats.median_interval`: order statistics, at least
  95 % coverage; below six repeats the range, with its smaller coverage said). A
  repeat whose run did not complete (diverged, crashed, or a settling time that
  was never reached) counts as +inf: it ranks behind every completed value, and a
  median is "failed" when more than half of the runs failed;
* per row, the share of the repeats in which each variant is best (the lowest
  value; a run that did not complete is never best), and the share in which the
  paper's order of the sliding-mode variants present holds (Table 2:
  FFOTSMCSPO < FOTSMCSPO < TSMCSPO < FOSMCSPO < SMCSPO; a run that did not
  complete ranks last, ``stats.order_holds``), each with its Wilson interval;
* a row is **resolved** when the interval of its best median lies entirely below
  the interval of the runner-up's: the two best are told apart at this number of
  repeats. Otherwise it is **unresolved**, and the table says so instead of
  naming a winner; more repeats, or none, may separate them.

Every metric of ``compare --metrics`` is aggregated the same way (lowest best);
a metric that does not apply to a run (``None``) stays a dash.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffotsmc_cli.analysis.stats import CONFIDENCE, median, median_interval, order_holds, wilson_interval


@dataclass
class Cell:
    """One variant on one row over the repeats."""

    values: list[float | None]  # one per repeat: a number, inf (did not complete), None (n/a)

    def __post_init__(self) -> None:
        got = [v for v in self.values if v is not None]
        self.applies = bool(got)
        self.n = len(got)
        self.completed = sum(1 for v in got if math.isfinite(v))
        if got:
            self.median = median(got)  # inf where the middle ones did not complete
            self.low, self.high, self.coverage = median_interval(got)
        else:
            self.median = self.low = self.high = self.coverage = math.nan


@dataclass
class Share:
    """k of n, with its Wilson interval."""

    k: int
    n: int

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.k, self.n)

    def text(self) -> str:
        if self.n == 0:
            return "-"
        lo, hi = self.interval
        return f"{self.k}/{self.n} ({100 * lo:.0f}-{100 * hi:.0f} %)"

    def to_json(self) -> dict[str, Any]:
        lo, hi = self.interval
        return {"k": self.k, "n": self.n, "ci": [_num(lo), _num(hi)]}


@dataclass
class RowSummary:
    best: str | None  # lowest median
    runner_up: str | None
    resolved: bool
    best_share: dict[str, Share]
    order_share: Share | None  # None: fewer than two of the paper's five present


@dataclass
class RepeatTable:
    """One metric over N repeats: cells per column (variant) and row."""

    metric: str
    title: str
    columns: list[str]
    rows: list[str]
    units: dict[str, str]
    cells: dict[str, dict[str, Cell]]  # column -> row -> cell
    repeats: int
    notes: list[str] = field(default_factory=list)

    def summary(self, row: str) -> RowSummary:
        from ffotsmc_cli.control.controller import PAPER_ORDER

        cells = {c: self.cells[c][row] for c in self.columns}
        live = {c: cell for c, cell in cells.items() if cell.applies and not math.isnan(cell.median)}
        ranked = sorted(live, key=lambda c: (live[c].median, self.columns.index(c)))
        ranked = [c for c in ranked if math.isfinite(live[c].median)]
        best = ranked[0] if ranked else None
        runner = ranked[1] if len(ranked) > 1 else None
        resolved = best is not None and (runner is None or live[best].high < live[runner].low)
        wins = {c: 0 for c in self.columns}
        judged = 0
        order = [c for c in PAPER_ORDER if c in self.columns and cells[c].applies]
        held = counted = 0
        for r in range(self.repeats):
            vals = {c: cells[c].values[r] for c in self.columns}
            finite = {c: v for c, v in vals.items() if v is not None and math.isfinite(v)}
            if any(v is not None for v in vals.values()):
                judged += 1
                if finite:
                    low = min(finite.values())
                    at = [c for c, v in finite.items() if v == low]
                    if len(at) == 1:  # an exact tie is a win for neither
                        wins[at[0]] += 1
            if len(order) >= 2 and all(vals[c] is not None for c in order):
                counted += 1
                held += order_holds([_as_result(vals[c]) for c in order])
        return RowSummary(
            best,
            runner,
            resolved,
            {c: Share(wins[c], judged) for c in self.columns},
            Share(held, counted) if len(order) >= 2 else None,
        )

    def ranking(self) -> list[str]:
        """Columns best first by their medians (``MaeTable.ranking``: mean rank over rows)."""
        from ffotsmc_cli.analysis.mae import MaeTable

        med = {c: {r: _nan_if_failed(self.cells[c][r]) for r in self.rows} for c in self.columns}
        return MaeTable(self.columns, self.rows, med, self.units, []).ranking()

    def to_json(self) -> dict[str, Any]:
        rows: dict[str, Any] = {}
        for r in self.rows:
            s = self.summary(r)
            rows[r] = {
                "best": s.best if s.resolved else None,
                "lowest_median": s.best,
                "runner_up": s.runner_up,
                "resolved": s.resolved,
                "best_share": {c: sh.to_json() for c, sh in s.best_share.items()},
                "paper_order_share": None if s.order_share is None else s.order_share.to_json(),
            }
        return {
            "medians": {c: {r: _json_median(self.cells[c][r]) for r in self.rows} for c in self.columns},
            "ci": {c: {r: _json_ci(self.cells[c][r]) for r in self.rows} for c in self.columns},
            "coverage": {c: {r: _num(self.cells[c][r].coverage) for r in self.rows} for c in self.columns},
            "completed": {c: {r: self.cells[c][r].completed for r in self.rows} for c in self.columns},
            "values": {
                c: {r: [_json_value(v) for v in self.cells[c][r].values] for r in self.rows}
                for c in self.columns
            },
            "rows": rows,
        }


def _as_result(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else v


def _nan_if_failed(cell: Cell) -> float:
    return cell.median if cell.applies and math.isfinite(cell.median) else math.nan


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _json_median(cell: Cell) -> float | None:
    return _num(cell.median) if cell.applies else None


def _json_ci(cell: Cell) -> list[float | None] | None:
    return [_num(cell.low), _num(cell.high)] if cell.applies else None


def _json_value(v: float | None) -> float | str | None:
    if v is None:
        return None
    return v if math.isfinite(v) else "failed"


def repeat_table(
    metric: str,
    title: str,
    columns: Sequence[str],
    rows: Sequence[str],
    units: dict[str, str],
    per_repeat: Sequence[dict[str, dict[str, float | None]]],
    notes: Sequence[str] = (),
) -> RepeatTable:
    """A :class:`RepeatTable` from one ``{column: {row: value}}`` per repeat; a value is
    a number, NaN or inf (the run did not complete: +inf here) or None (n/a)."""

    def val(v: float | None) -> float | None:
        if v is None:
            return None
        return math.inf if not math.isfinite(v) else float(v)

    cells = {
        c: {r: Cell([val(rep.get(c, {}).get(r, math.nan)) for rep in per_repeat]) for r in rows}
        for c in columns
    }
    return RepeatTable(
        metric, title, list(columns), list(rows), dict(units), cells, len(per_repeat), list(notes)
    )


# --- rendering -------------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    if math.isnan(v):
        return "-"
    if math.isinf(v):
        return "failed"
    return f"{v:.5g}" if v == 0 or abs(v) >= 1e-3 else f"{v:.4e}"


def _cell_text(cell: Cell) -> str:
    if not cell.applies:
        return "-"
    if math.isinf(cell.median):
        return f"failed ({cell.n - cell.completed}/{cell.n})"
    return f"{_fmt(cell.median)} [{_fmt(cell.low)}, {_fmt(cell.high)}]"


def render_repeats(
    tables: Sequence[RepeatTable], fmt: str, notes: Sequence[str] = (), extra: dict | None = None
) -> str:
    """``table``, ``markdown``, ``csv`` or ``json`` of the metrics of a repeated comparison.

    JSON: ``"repeats": N``, and per metric its medians under the metric's name
    (``"mae"``: ``{variant: {row: median}}``, as without repeats), the intervals under
    ``"<metric>_ci"`` (``[low, high]``), and the rest under ``"<metric>_repeats"``
    (every repeat's value, the interval's coverage, completed runs, and per row the
    best, whether it is resolved, and the shares with their intervals). CSV: one line
    per metric, row and variant with every number, the repeats' values last.
    """
    extra = dict(extra or {})
    n = tables[0].repeats if tables else 0
    if fmt == "json":
        out: dict[str, Any] = {"repeats": n, "confidence": CONFIDENCE, **extra}
        for t in tables:
            j = t.to_json()
            out[t.metric] = j.pop("medians")
            out[f"{t.metric}_ci"] = j.pop("ci")
            out[f"{t.metric}_repeats"] = j
        out["metric_units"] = {t.metric: {r: t.units[r] for r in t.rows} for t in tables}
        if tables:
            out["ranking"] = tables[0].ranking()
        out["notes"] = [*(nt for t in tables for nt in t.notes), *notes]
        return json.dumps(out, indent=2)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(
            [
                "metric", "row", "unit", "variant", "median", "ci_low", "ci_high", "coverage",
                "completed", "repeats", "best_k", "best_share_low", "best_share_high",
                "paper_order_k", "paper_order_n", "resolved",
                *(f"repeat_{r}" for r in range(n)),
            ]
        )  # fmt: skip
        for t in tables:
            for r in t.rows:
                s = t.summary(r)
                for c in t.columns:
                    cell = t.cells[c][r]
                    sh = s.best_share[c]
                    lo, hi = sh.interval
                    w.writerow(
                        [
                            t.metric, r, t.units[r], c, _csv(cell.median), _csv(cell.low), _csv(cell.high),
                            _csv(cell.coverage), cell.completed, cell.n, sh.k, _csv(lo), _csv(hi),
                            "" if s.order_share is None else s.order_share.k,
                            "" if s.order_share is None else s.order_share.n,
                            "yes" if s.resolved else "no",
                            *(_csv_value(v) for v in cell.values),
                        ]
                    )  # fmt: skip
        return buf.getvalue()
    parts = [_render_one(t, fmt) for t in tables]
    text = "\n".join(parts)
    all_notes = [*(nt for t in tables for nt in t.notes), *notes]
    return text + "".join(f"note: {nt}\n" for nt in all_notes)


def _csv(v: float) -> str:
    return repr(v) if math.isfinite(v) else ("inf" if v == math.inf else "")


def _csv_value(v: float | None) -> str:
    if v is None:
        return ""
    return repr(v) if math.isfinite(v) else "failed"


def _render_one(t: RepeatTable, fmt: str) -> str:
    header = ["", "unit", *t.columns, "best in (95 % CI)", "paper's order (95 % CI)", "row"]
    lines = []
    for r in t.rows:
        s = t.summary(r)
        cells = []
        for c in t.columns:
            text = _cell_text(t.cells[c][r])
            mark = c == s.best and s.resolved
            cells.append(f"**{text}**" if fmt == "markdown" and mark else (text + " *" if mark else text))
        top = s.best_share.get(s.best) if s.best else None
        best_in = f"{s.best} {top.text()}" if top is not None and s.best else "-"
        order = "-" if s.order_share is None else s.order_share.text()
        verdict = "resolved" if s.resolved else ("unresolved" if s.best else "-")
        lines.append([r, t.units[r], *cells, best_in, order, verdict])
    coverage = sorted(
        {round(t.cells[c][r].coverage, 4) for c in t.columns for r in t.rows if t.cells[c][r].applies}
    )
    cov = (
        f"{100 * coverage[0]:.2f} %" if len(coverage) == 1 else "at least 95 %"
    ) if coverage and min(coverage) >= CONFIDENCE else (
        f"{100 * min(coverage):.2f} % (fewer than six repeats: the range)" if coverage else "-"
    )  # fmt: skip
    head = f"{t.title}, median [interval] of {t.repeats} repeats; the interval of the median covers {cov}"
    ranking = t.ranking()
    footer = (
        ("Best of a resolved row in bold. " if fmt == "markdown" else "* best of a resolved row. ")
        + "Unresolved: the intervals of the two lowest medians overlap. "
        + "Ranking of the medians (best first): "
        + " < ".join(ranking)
    )
    if fmt == "markdown":
        out = [
            f"### {head}",
            "",
            "| " + " | ".join(header) + " |",
            "|" + "|".join("---" for _ in header) + "|",
        ]
        out += ["| " + " | ".join(row) + " |" for row in lines]
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(header, *lines, strict=False)]
        fmt_row = lambda row: "  ".join(str(x).rjust(w) for x, w in zip(row, widths, strict=False))  # noqa: E731
        out = [head, "", fmt_row(header), fmt_row(["-" * w for w in widths])]
        out += [fmt_row(row) for row in lines]
    out += ["", footer]
    return "\n".join(out) + "\n"


def tables_from_repeats(
    repeats: Sequence[Sequence[Any]],
    plant: str,
    metrics: Sequence[str],
    *,
    band: float,
    cutoff_hz: float,
) -> list[RepeatTable]:
    """One :class:`RepeatTable` per metric of the runs (``run.setup.RunResult``) of each
    repeat, every repeat's table built as ``compare`` builds one run's (the other
    metrics read from the logs)."""
    from ffotsmc_cli.analysis.mae import candidate_from_result, comparison_table
    from ffotsmc_cli.analysis.metrics import report_from_results

    if list(metrics) == ["mae"]:
        reports = [
            (comparison_table([candidate_from_result(x, plant) for x in runs]), []) for runs in repeats
        ]
    else:
        reports = []
        for runs in repeats:
            rep = report_from_results(runs, plant, metrics, band=band, cutoff_hz=cutoff_hz)
            reports.append((rep.mae, rep.tables))
    return _aggregate(reports, metrics)


def tables_from_folder(
    folder: str | Path, metrics: Sequence[str], *, band: float, cutoff_hz: float
) -> tuple[list[RepeatTable], int]:
    """The tables of a finished repeated comparison from its logs
    (``FOLDER/repeat-NNN/*.mcap``, as ``compare --repeats`` writes them), and the
    number of repeats found; ValueError (one line) for a folder that holds none."""
    from ffotsmc_cli.analysis.mae import candidate_from_log, comparison_table
    from ffotsmc_cli.analysis.metrics import report_from_logs
    from ffotsmc_cli.logs import read_log

    base = Path(folder)
    subs = sorted(p for p in base.iterdir() if p.is_dir() and p.name.startswith("repeat-"))
    runs = [sorted(str(f) for f in sub.glob("*.mcap")) for sub in subs]
    runs = [r for r in runs if r]
    if not runs:
        raise ValueError(f"{base}: holds no repeat-NNN folders of logs (written by compare --repeats)")
    reports = []
    for paths in runs:
        if list(metrics) == ["mae"]:
            reports.append((comparison_table([candidate_from_log(read_log(p)) for p in paths]), []))
        else:
            rep = report_from_logs(paths, metrics, band=band, cutoff_hz=cutoff_hz)
            reports.append((rep.mae, rep.tables))
    return _aggregate(reports, metrics), len(runs)


def _aggregate(reports: Sequence[tuple[Any, Sequence[Any]]], metrics: Sequence[str]) -> list[RepeatTable]:
    """One :class:`RepeatTable` per metric from each repeat's (MAE table, other tables)."""
    from ffotsmc_cli.analysis.metrics import TITLES

    per_metric: dict[str, list[dict[str, dict[str, float | None]]]] = {m: [] for m in metrics}
    layout: dict[str, tuple[list[str], list[str], dict[str, str], str]] = {}
    notes: list[str] = []
    for r, (mae, tables) in enumerate(reports):
        notes += [f"repeat {r}: {n}" for n in mae.notes]
        if "mae" in metrics:
            per_metric["mae"].append(mae.values)  # type: ignore[arg-type]
            layout.setdefault("mae", (mae.columns, mae.rows, mae.units, TITLES["mae"]))
        for t in tables:
            notes += [f"repeat {r}: {n}" for n in t.notes]
            per_metric[t.metric].append(t.values)
            layout.setdefault(t.metric, (t.columns, t.rows, t.units, t.title))
    out = []
    for m in metrics:
        if m not in layout:
            continue
        columns, rows, units, title = layout[m]
        out.append(repeat_table(m, title, columns, rows, units, per_metric[m]))
    if out:
        out[-1].notes += notes
    return out
