"""How a tuned comparison depends on its budget and on the tuner's seed (``ffotsmc tune-budget``).

``ffotsmc tune CONFIG --variants ...`` tunes each controller with the same budget
and compares the best of each. Whether that ranking is a property of the
controllers or of the search is a question of two numbers: the budget (would more
trials change the order?) and the seed (would another search, as long, give
another order?). This module reads the stored studies of one or more tunings (one
Optuna storage per tuner seed, as ``tune --seed S --storage ...`` writes them) and
answers both from the trials already run, without running any:

* the **score** of a controller at budget B is the geometric mean over the rows
  (joints in deg, Cartesian axes in mm) of the MAE of its best trial among the
  first B (trial order = the tuner's order; best by the study's own objective,
  as ``tune`` picks it). Every controller is scored on the same rows, so the
  scores compare across controllers; with the default objective (``ratio``: the
  geometric mean of each row's MAE over the config's gains' MAE) the best trial
  is also the one of lowest score;
* the **ranking** at budget B, per seed, and the budget from which it no longer
  changes up to the last budget (*stable from*);
* at the last budget, for each pair of controllers, in how many seeds the first
  is ahead, behind, or tied with the second (ties, and seeds where neither
  scores, are dropped from the test). With k seeds, a pair on which all seeds
  agree has a two-sided sign test p = 2^(1 - k): 0.25 for 3 seeds, below 0.05 only from 6 seeds on. That is
  the power argument for the number of seeds: three tuner seeds can show that an
  order is not yet settled, never that it is. A pair on which the seeds split is
  *unresolved* at that budget.

A trial counts when it completed (a finite objective and an MAE on every row); a
failed or pruned one takes its place in the budget and scores nothing, as in the
study. ``tests/test_tune_budget.py`` checks the table against scores computed by
hand from the stored trials.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffotsmc_cli.analysis.stats import median
from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.control.controller import paper_rank

#: Budgets reported when none are asked for (those up to the largest study's trials,
#: and that one).
DEFAULT_BUDGETS = (10, 25, 50, 100, 150, 200, 250, 300, 500, 1000)


@dataclass(frozen=True)
class Trial:
    """A stored trial: its number, the study's objective, and its MAE per row (None:
    did not complete)."""

    number: int
    value: float | None
    mae: dict[str, float] | None


@dataclass
class BudgetTable:
    """Scores, rankings and pair counts of tunings by budget (module docstring)."""

    seeds: list[int]
    controllers: list[str]
    budgets: list[int]
    rows: list[str]
    #: (seed, controller, budget) -> score (None: no trial completed within the budget).
    score: dict[tuple[int, str, int], float | None] = field(default_factory=dict)
    #: (seed, controller, budget) -> number of the best trial within the budget.
    best_trial: dict[tuple[int, str, int], int | None] = field(default_factory=dict)
    #: (seed, controller) -> trials stored.
    trials: dict[tuple[int, str], int] = field(default_factory=dict)

    def ranking(self, seed: int, budget: int) -> list[str]:
        """Controllers best first at ``budget`` (those without a score last, in paper order)."""
        scored = [c for c in self.controllers if self.score[(seed, c, budget)] is not None]
        rest = [c for c in self.controllers if c not in scored]
        return sorted(scored, key=lambda c: (self.score[(seed, c, budget)], paper_rank(c))) + rest

    def stable_from(self, seed: int) -> int:
        """The smallest budget from which the ranking of ``seed`` is the last budget's."""
        last = self.ranking(seed, self.budgets[-1])
        out = self.budgets[-1]
        for b in reversed(self.budgets):
            if self.ranking(seed, b) != last:
                break
            out = b
        return out

    def ahead(self, a: str, b: str, budget: int | None = None) -> tuple[int, int]:
        """(seeds in which ``a`` scores lower than ``b``, seeds in which it scores higher)
        at ``budget`` (default: the last); a seed in which they tie, or neither scores,
        counts for neither; one that scores beats one that does not."""
        budget = self.budgets[-1] if budget is None else budget
        wins = losses = 0
        for s in self.seeds:
            x, y = self.score[(s, a, budget)], self.score[(s, b, budget)]
            if x == y:
                continue
            if y is None or (x is not None and x < y):
                wins += 1
            else:
                losses += 1
        return wins, losses

    def pairs(self) -> list[tuple[str, str, int, int]]:
        """Every pair (a, b, seeds with a ahead, seeds with b ahead), a before b in the
        median ranking."""
        order = self.median_order()
        return [(a, b, *self.ahead(a, b)) for i, a in enumerate(order) for b in order[i + 1 :]]

    def median_order(self, budget: int | None = None) -> list[str]:
        """Controllers by their median rank over the seeds at ``budget`` (default: the last)."""
        budget = self.budgets[-1] if budget is None else budget
        rankings = [self.ranking(s, budget) for s in self.seeds]
        rank = {c: median(r.index(c) for r in rankings) for c in self.controllers}
        return sorted(self.controllers, key=lambda c: (rank[c], paper_rank(c)))

    @staticmethod
    def sign_p(wins: int, losses: int) -> float:
        """Two-sided sign-test p of ``wins`` seeds one way and ``losses`` the other (ties
        dropped); 1 where no seed decides."""
        k = wins + losses
        if k == 0:
            return 1.0
        m = max(wins, losses)
        tail = sum(math.comb(k, i) for i in range(m, k + 1)) / 2**k
        return min(1.0, 2 * tail)


def read_tunings(storages: Sequence[str]) -> dict[tuple[int, str], list[Trial]]:
    """(seed, controller) -> its trials in order, from each storage and every ``ffotsmc
    tune`` study in it. A storage is an SQLite file (a path or a ``sqlite:///`` URL),
    which is only read: one that does not exist is an error, never created, and
    Optuna opens a private copy of it (opening a storage, Optuna adds the tables and
    version rows it misses). Another Optuna URL (``postgresql://...``) is opened as
    ``tune`` opens it."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ffotsmc-tune-budget-") as tmp:
        return _read_tunings(storages, Path(tmp))


def _read_tunings(storages: Sequence[str], tmp: Path) -> dict[tuple[int, str], list[Trial]]:
    import shutil

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    out: dict[tuple[int, str], list[Trial]] = {}
    where: dict[tuple[int, str], str] = {}
    for n, storage in enumerate(storages):
        url = str(storage)
        if "://" not in url or url.startswith("sqlite:///"):
            p = Path(url.removeprefix("sqlite:///")) if "://" in url else Path(url)
            if not p.is_file():
                raise ConfigError(f"{url}: no such tuning storage (an SQLite file of `ffotsmc tune`)")
            problem = _sqlite_problem(p)
            if problem:
                raise ConfigError(f"{url}: not an Optuna storage ({problem})")
            copy = tmp / f"{n}.db"
            try:
                shutil.copyfile(p, copy)
            except OSError as exc:
                raise ConfigError(f"{url}: cannot read it ({exc.strerror or exc})") from None
            url = f"sqlite:///{copy}"
        try:
            summaries = optuna.get_all_study_summaries(url)
        except Exception as exc:  # noqa: BLE001 - not an Optuna storage, or a damaged one
            first = str(exc).splitlines()[0] if str(exc) else ""
            raise ConfigError(f"{storage}: not an Optuna storage ({type(exc).__name__}: {first})") from None
        for summary in summaries:
            st = optuna.load_study(study_name=summary.study_name, storage=url)
            variant, seed = st.user_attrs.get("variant"), st.user_attrs.get("seed")
            if not isinstance(variant, str) or not isinstance(seed, int):
                continue  # not a study of ffotsmc tune
            key = (seed, variant)
            if key in out:
                raise ConfigError(
                    f"{storage}: {variant} with seed {seed} is also in {where[key]}; give each tuning once"
                )
            where[key] = str(storage)
            out[key] = [_trial(t) for t in sorted(st.trials, key=lambda t: t.number)]
    if not out:
        raise ConfigError("no study of `ffotsmc tune` in " + ", ".join(map(str, storages)))
    return out


def _sqlite_problem(path: Path) -> str | None:
    """Why ``path`` is not an SQLite file of Optuna's, or None; read only (Optuna itself
    would add its tables to any SQLite file it is given)."""
    import sqlite3

    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            names = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        finally:
            con.close()
    except sqlite3.Error as exc:
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'unreadable'}"
    return None if {"studies", "trials"} <= names else "an SQLite file without Optuna's tables"


def _trial(t: Any) -> Trial:
    import optuna

    mae = t.user_attrs.get("mae")
    done = (
        t.state == optuna.trial.TrialState.COMPLETE
        and t.value is not None
        and math.isfinite(t.value)
        and isinstance(mae, dict)
        and mae
        and all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in mae.values())
    )
    return Trial(t.number, float(t.value) if done else None, dict(mae) if done else None)


def geometric_mean(values: Sequence[float]) -> float:
    """exp of the mean log, summed in the given order."""
    return math.exp(math.fsum(math.log(v) for v in values) / len(values))


def budget_table(
    tunings: dict[tuple[int, str], list[Trial]], budgets: Sequence[int] | None = None
) -> BudgetTable:
    """The :class:`BudgetTable` of ``tunings`` (:func:`read_tunings`). ``budgets``: the
    trial counts to report (default :data:`DEFAULT_BUDGETS` up to the largest study,
    and its size); each is at most the smallest study's size."""
    seeds = sorted({s for s, _ in tunings})
    controllers = sorted({c for _, c in tunings}, key=paper_rank)
    missing = [f"{c} (seed {s})" for s in seeds for c in controllers if (s, c) not in tunings]
    if missing:
        raise ConfigError("every controller needs a tuning with every seed; missing: " + ", ".join(missing))
    smallest = min(len(t) for t in tunings.values())
    if budgets is None:
        budgets = [b for b in DEFAULT_BUDGETS if b < smallest] + [smallest]
    budgets = sorted(set(int(b) for b in budgets))
    if not budgets or budgets[0] < 1 or budgets[-1] > smallest:
        raise ConfigError(f"--budgets: each from 1 to {smallest} (the smallest study's trials)")
    rows: list[str] = []
    for trials in tunings.values():
        for t in trials:
            if t.mae:
                rows = rows or list(t.mae)
                if list(t.mae) != rows:
                    raise ConfigError("the tunings score different rows; they are not one comparison")
    table = BudgetTable(seeds, controllers, budgets, rows)
    for (s, c), trials in tunings.items():
        table.trials[(s, c)] = len(trials)
        best: Trial | None = None
        done = 0
        for b in budgets:
            for t in trials[done:b]:
                if t.value is not None and (best is None or t.value < best.value):  # type: ignore[operator]
                    best = t
            done = b
            table.score[(s, c, b)] = None if best is None else geometric_mean(list(best.mae.values()))  # type: ignore[union-attr]
            table.best_trial[(s, c, b)] = None if best is None else best.number
    return table


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.5g}"


def render(table: BudgetTable, fmt: str = "markdown") -> str:
    """The scores by budget, the rankings and their stability, and the pairs (module docstring)."""
    if fmt == "json":
        return json.dumps(
            {
                "rows": table.rows,
                "budgets": table.budgets,
                "seeds": table.seeds,
                "score": {
                    str(s): {
                        c: {str(b): table.score[(s, c, b)] for b in table.budgets} for c in table.controllers
                    }
                    for s in table.seeds
                },
                "best_trial": {
                    str(s): {
                        c: {str(b): table.best_trial[(s, c, b)] for b in table.budgets}
                        for c in table.controllers
                    }
                    for s in table.seeds
                },
                "ranking": {
                    str(s): {str(b): table.ranking(s, b) for b in table.budgets} for s in table.seeds
                },
                "stable_from": {str(s): table.stable_from(s) for s in table.seeds},
                "pairs": [
                    {
                        "ahead": a,
                        "behind": b,
                        "seeds_ahead": w,
                        "seeds_behind": lo,
                        "seeds": len(table.seeds),
                        "sign_p": table.sign_p(w, lo),
                    }
                    for a, b, w, lo in table.pairs()
                ],
            },
            indent=2,
        )
    md = fmt == "markdown"
    lines = [
        f"Score: geometric mean over the {len(table.rows)} rows ({', '.join(table.rows)}) of the MAE of each "
        "controller's best trial within the budget (lower is better; deg and mm as in the tables).",
        "",
    ]
    last = table.budgets[-1]
    lines.append(f"At {last} trials, each seed's score and rank, controllers in their median rank's order:")
    head = ["controller", *(f"seed {s}" for s in table.seeds), "ranks"]
    lines.append(_row(head, md))
    if md:
        lines.append("|" + "---|" * len(head))
    for c in table.median_order():
        ranks = [table.ranking(s, last).index(c) + 1 for s in table.seeds]
        cells = [c, *(_num(table.score[(s, c, last)]) for s in table.seeds), ", ".join(map(str, ranks))]
        lines.append(_row(cells, md))
    lines.append(
        "ranking stable from: "
        + ", ".join(f"seed {s} {table.stable_from(s)} trials" for s in table.seeds)
        + f" (of {last})"
    )
    lines.append("")
    for s in table.seeds:
        lines.append(f"Seed {s}:")
        head = ["budget", *table.controllers, "ranking (best first)"]
        lines.append(_row(head, md))
        if md:
            lines.append("|" + "---|" * len(head))
        for b in table.budgets:
            cells = [
                str(b),
                *(_num(table.score[(s, c, b)]) for c in table.controllers),
                " < ".join(table.ranking(s, b)),
            ]
            lines.append(_row(cells, md))
        lines.append(f"ranking stable from {table.stable_from(s)} trials (of {table.budgets[-1]})")
        lines.append("")
    k = len(table.seeds)
    lines.append(
        f"Pairs at {last} trials, over {k} seed{'s' if k != 1 else ''} (median order; sign test, two-sided):"
    )
    head = ["ahead", "behind", "seeds ahead / behind / tied", "p", "verdict"]
    lines.append(_row(head, md))
    if md:
        lines.append("|" + "---|" * len(head))
    for a, b, w, lo in table.pairs():
        p = table.sign_p(w, lo)
        if p < 0.05:
            verdict = "resolved"
        elif w + lo and min(w, lo) == 0:
            verdict = "the seeds agree, p >= 0.05"
        else:
            verdict = "unresolved"
        lines.append(_row([a, b, f"{w} / {lo} / {k - w - lo}", f"{p:.3g}", verdict], md))
    lines.append("")
    lines.append(
        f"With {k} seed{'s' if k != 1 else ''} the smallest possible p is {table.sign_p(k, 0):.3g}; "
        f"{_seeds_needed()} seeds that all agree are the fewest that give p < 0.05."
    )
    return "\n".join(lines)


def _seeds_needed(alpha: float = 0.05) -> int:
    k = 1
    while 2.0 ** (1 - k) >= alpha:
        k += 1
    return k


def _row(cells: Sequence[str], md: bool) -> str:
    return "| " + " | ".join(cells) + " |" if md else "  ".join(f"{c:>10}" for c in cells)
