"""The tuning objectives (tune/objective.py) on hand-computed values."""

from __future__ import annotations

import math

import pytest

from ffotsmc_cli.tune.objective import Objective, rows_score


def test_the_ratio_objective_is_the_geometric_mean_of_the_rows_ratios():
    ref = ({"joint1": 2.0, "joint2": 0.5, "x": 4.0},)
    obj = Objective("ratio", reference=ref)
    # ratios 1/2, 2, 2: exp((ln 1/2 + ln 2 + ln 2) / 3) = 2^(1/3)
    assert obj.score_row({"joint1": 1.0, "joint2": 1.0, "x": 8.0}) == pytest.approx(2 ** (1 / 3), rel=1e-15)
    assert obj.score_row(dict(ref[0])) == 1.0  # the config's gains score 1


def test_the_ratio_objective_does_not_depend_on_the_rows_units():
    # The same errors with the Cartesian row in m instead of mm (reference alike): the
    # same score; the old mean objective changes by a factor the unit sets.
    mm = Objective("ratio", reference=({"joint1": 0.01, "x": 0.2},))
    m = Objective("ratio", reference=({"joint1": 0.01, "x": 0.0002},))
    assert mm.score_row({"joint1": 0.005, "x": 0.1}) == pytest.approx(
        m.score_row({"joint1": 0.005, "x": 0.0001})
    )
    mean = Objective("mean")
    assert mean.score_row({"joint1": 0.005, "x": 0.1}) != pytest.approx(
        mean.score_row({"joint1": 0.005, "x": 0.0001})
    )


def test_each_draw_is_scored_against_its_own_reference():
    obj = Objective("ratio", "mean", draws=((), ()), source="s", reference=({"joint1": 1.0}, {"joint1": 4.0}))
    rows = [{"status": "completed", "mae": {"joint1": 2.0}}, {"status": "completed", "mae": {"joint1": 2.0}}]
    score, why = rows_score(rows, obj)
    assert why == "" and score == pytest.approx((2.0 + 0.5) / 2)


def test_a_missing_or_failed_row_is_not_a_score():
    obj = Objective("ratio", reference=({"joint1": 1.0, "x": 1.0},))
    assert math.isnan(obj.score_row({"joint1": 1.0}))
    assert math.isnan(obj.score_row({"joint1": 1.0, "x": math.inf}))
    score, why = rows_score([{"status": "diverged", "reason": "limit"}], obj)
    assert score is None and why.startswith("draw 0: diverged")
