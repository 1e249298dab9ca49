"""``ffotsmc tune-budget`` (tune/budget.py): the tuned comparison by budget and tuner seed.

Two real tunings (SISO, two variants, two seeds, a few trials each) are read back;
every score is recomputed here from the stored trials with Optuna's own API, and the
sign test against its closed form 2^(1 - k) for unanimous seeds.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from ffotsmc_cli.tune.budget import BudgetTable, Trial, budget_table

TRIALS = 6


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


@pytest.fixture(scope="module")
def tunings(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tunings")
    stores = []
    for seed in (0, 1):
        db = tmp / f"s{seed}.db"
        r = _cli(
            "tune", "siso/paper-fig3", "--variants", "SMCSPO,FFOTSMCSPO", "--trials", str(TRIALS),
            "--seed", str(seed), "--set", "run.duration_s=0.4", "--storage", f"sqlite:///{db}",
            "--out", str(tmp / f"out{seed}"), "-q",
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        stores.append(db)
    return stores


def _best_scores_by_hand(db, budget: int) -> dict[str, float]:
    """Each variant's best trial (by the study's objective) among the first ``budget``,
    and the geometric mean of its MAE rows."""
    import optuna

    url = f"sqlite:///{db}"
    out = {}
    for s in optuna.get_all_study_summaries(url):
        st = optuna.load_study(study_name=s.study_name, storage=url)
        done = [
            t for t in st.trials
            if t.number < budget and t.state.name == "COMPLETE" and math.isfinite(t.value or math.nan)
        ]  # fmt: skip
        best = min(done, key=lambda t: (t.value, t.number))
        rows = list(best.user_attrs["mae"].values())
        out[st.user_attrs["variant"]] = math.exp(sum(math.log(v) for v in rows) / len(rows))
    return out


def test_the_scores_are_the_best_trials_geometric_means(tunings):
    r = _cli("tune-budget", *map(str, tunings), "--budgets", "2,4,6", "--format", "json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["budgets"] == [2, 4, 6] and got["seeds"] == [0, 1]
    for seed, db in enumerate(tunings):
        for budget in (2, 4, 6):
            want = _best_scores_by_hand(db, budget)
            for variant, score in want.items():
                assert got["score"][str(seed)][variant][str(budget)] == pytest.approx(score, rel=1e-12)
            ranking = sorted(want, key=want.get)
            assert got["ranking"][str(seed)][str(budget)] == ranking
    pair = got["pairs"][0]
    assert pair["seeds"] == 2 and pair["seeds_ahead"] >= pair["seeds_behind"]
    assert pair["sign_p"] == (0.5 if (pair["seeds_ahead"], pair["seeds_behind"]) == (2, 0) else 1.0)


def test_the_default_budgets_end_at_the_studies_size_and_the_table_prints(tunings):
    r = _cli("tune-budget", *map(str, tunings), "--format", "markdown")
    assert r.returncode == 0, r.stderr
    assert f"| {TRIALS} |" in r.stdout and "| 10 |" not in r.stdout  # the default budgets end at 6
    assert "ranking stable from" in r.stdout and "6 seeds that all agree" in r.stdout


def test_the_ranking_is_stable_from_the_budget_after_its_last_change():
    trials = {
        (0, "SMCSPO"): [Trial(0, 3.0, {"a": 3.0}), Trial(1, 1.0, {"a": 1.0}), Trial(2, None, None)],
        (0, "FFOTSMCSPO"): [Trial(0, 2.0, {"a": 2.0}), Trial(1, None, None), Trial(2, 1.5, {"a": 1.5})],
    }
    t: BudgetTable = budget_table(trials, [1, 2, 3])
    assert [t.ranking(0, b) for b in (1, 2, 3)] == [
        ["FFOTSMCSPO", "SMCSPO"],
        ["SMCSPO", "FFOTSMCSPO"],
        ["SMCSPO", "FFOTSMCSPO"],
    ]
    assert t.stable_from(0) == 2
    assert t.score[(0, "FFOTSMCSPO", 2)] == 2.0  # a failed trial scores nothing
    assert t.best_trial[(0, "FFOTSMCSPO", 3)] == 2


@pytest.mark.parametrize("k", [1, 3, 5, 6, 8])
def test_unanimous_seeds_have_the_sign_tests_closed_form(k):
    trials = {
        (s, c): [Trial(0, 1.0, {"a": 1.0 + (c == "SMCSPO")})] for s in range(k) for c in ("SMCSPO", "TSMCSPO")
    }
    t = budget_table(trials)
    assert t.ahead("TSMCSPO", "SMCSPO") == (k, 0)
    assert t.sign_p(k, 0) == pytest.approx(min(1.0, 2.0 ** (1 - k)), rel=1e-15)


def test_ties_and_unscored_seeds_are_dropped_from_the_sign_test():
    a, b = "TSMCSPO", "SMCSPO"
    scores = {0: (1.0, 2.0), 1: (1.0, 2.0), 2: (3.0, 3.0), 3: (None, None), 4: (1.0, None), 5: (None, 1.0)}
    trials = {
        (s, c): [Trial(0, 1.0, {"r": v}) if v is not None else Trial(0, None, None)]
        for s, pair in scores.items()
        for c, v in zip((a, b), pair, strict=True)
    }
    t = budget_table(trials)
    assert t.ahead(a, b) == (3, 1)  # seeds 0, 1, 4 for a; 5 for b; 2 (tie) and 3 (none) dropped
    # two-sided sign test of 3 against 1: 2 * P(X >= 3 | n = 4) = 2 * 5/16
    assert t.sign_p(3, 1) == pytest.approx(0.625, rel=1e-15)
    assert t.sign_p(0, 0) == 1.0


def test_bad_storages_are_one_line(tmp_path, tunings):
    from ffotsmc_cli.config.types import ConfigError
    from ffotsmc_cli.tune.budget import read_tunings

    r = _cli("tune-budget", str(tmp_path / "none.db"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such tuning storage" in r.stderr
    assert not (tmp_path / "none.db").exists()  # never created
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not sqlite" * 100)
    r = _cli("tune-budget", str(junk), "--budgets", "5,x")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--budgets" in r.stderr
    with pytest.raises(ConfigError, match="not an Optuna storage"):
        read_tunings([str(junk)])
    import sqlite3

    other = tmp_path / "other.db"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.commit()
    before = other.read_bytes()
    with pytest.raises(ConfigError, match="without Optuna's tables"):
        read_tunings([str(other)])
    assert other.read_bytes() == before  # not given Optuna's tables
    stored = tunings[0].read_bytes()
    assert read_tunings([f"sqlite:///{tunings[0]}"])
    assert tunings[0].read_bytes() == stored  # read through a copy: not a byte changed
    with pytest.raises(ConfigError, match="no such tuning storage"):
        read_tunings([f"sqlite:///{tmp_path / 'missing.db'}"])
    assert not (tmp_path / "missing.db").exists()
    with pytest.raises(ConfigError, match="give each tuning once"):
        read_tunings([str(tunings[0]), str(tunings[0])])
    with pytest.raises(ConfigError, match=f"each from 1 to {TRIALS}"):
        budget_table(read_tunings([str(tunings[0])]), [TRIALS + 1])
