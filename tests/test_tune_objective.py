"""The tuning objectives (tune/objective.py) on hand-computed values."""

from __future__ import annotations

import math

import pytest

from ffotsmc_cli.tune.objective import Objective, rows_score


def test_the_ratio_objective_is_the_geometric_mean_of_the_rows_ratios():
    ref = ({"mae": {"joint1": 2.0, "joint2": 0.5, "x": 4.0}},)
    obj = Objective("ratio", reference=ref)
    # ratios 1/2, 2, 2: exp((ln 1/2 + ln 2 + ln 2) / 3) = 2^(1/3)
    assert obj.score_row({"joint1": 1.0, "joint2": 1.0, "x": 8.0}) == pytest.approx(2 ** (1 / 3), rel=1e-15)
    assert obj.score_row(dict(ref[0]["mae"])) == 1.0  # the config's gains score 1


def test_the_ratio_objective_does_not_depend_on_the_rows_units():
    # The same errors with the Cartesian row in m instead of mm (reference alike): the
    # same score; the old mean objective changes by a factor the unit sets.
    mm = Objective("ratio", reference=({"mae": {"joint1": 0.01, "x": 0.2}},))
    m = Objective("ratio", reference=({"mae": {"joint1": 0.01, "x": 0.0002}},))
    assert mm.score_row({"joint1": 0.005, "x": 0.1}) == pytest.approx(
        m.score_row({"joint1": 0.005, "x": 0.0001})
    )
    mean = Objective("mean")
    assert mean.score_row({"joint1": 0.005, "x": 0.1}) != pytest.approx(
        mean.score_row({"joint1": 0.005, "x": 0.0001})
    )


def test_each_draw_is_scored_against_its_own_reference():
    obj = Objective(
        "ratio",
        "mean",
        draws=((), ()),
        source="s",
        reference=({"mae": {"joint1": 1.0}}, {"mae": {"joint1": 4.0}}),
    )
    rows = [{"status": "completed", "mae": {"joint1": 2.0}}, {"status": "completed", "mae": {"joint1": 2.0}}]
    score, why = rows_score(rows, obj)
    assert why == "" and score == pytest.approx((2.0 + 0.5) / 2)


def test_a_missing_or_failed_row_is_not_a_score():
    obj = Objective("ratio", reference=({"mae": {"joint1": 1.0, "x": 1.0}},))
    assert math.isnan(obj.score_row({"joint1": 1.0}))
    assert math.isnan(obj.score_row({"joint1": 1.0, "x": math.inf}))
    score, why = rows_score([{"status": "diverged", "reason": "limit"}], obj)
    assert score is None and why.startswith("draw 0: diverged")


def test_a_weighted_objective_of_mae_and_chattering_weighs_each_ratio():
    from ffotsmc_cli.tune.objective import parse_objective

    row, robust, weights = parse_objective("mae:1,chattering:0.5", "mean")
    assert (row, robust, weights) == ("ratio", "mean", (("mae", 1.0), ("chattering", 0.5)))
    ref = ({"mae": {"joint1": 1.0, "x": 2.0}, "chattering": {"joint1": 100.0}},)
    obj = Objective(row, weights=weights, reference=ref)
    assert obj.metrics == ("chattering",)  # recorded by every trial's run
    run = {"mae": {"joint1": 0.5, "x": 1.0}, "metrics": {"chattering": {"joint1": 400.0}}}
    # MAE ratio 1/2 on both rows, chattering ratio 4: exp((1 ln(1/2) + 0.5 ln 4) / 1.5) = 1
    assert obj.score_run(run) == pytest.approx(1.0, abs=1e-15)
    # MAE in metres instead of millimetres on x: the same score
    ref_m = ({"mae": {"joint1": 1.0, "x": 0.002}, "chattering": {"joint1": 100.0}},)
    run_m = {"mae": {"joint1": 0.5, "x": 0.001}, "metrics": {"chattering": {"joint1": 400.0}}}
    assert Objective(row, weights=weights, reference=ref_m).score_run(run_m) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize(
    "text, message",
    [
        ("mae:1,jerk:2", "'jerk' is no metric"),
        ("chattering:-1", "positive number"),
        ("mae:x", "expected a number"),
    ],
)
def test_bad_weighted_objectives_are_one_line(text, message):
    from ffotsmc_cli.config.types import ConfigError
    from ffotsmc_cli.tune.objective import parse_objective

    with pytest.raises(ConfigError, match=message):
        parse_objective(text, "mean")
