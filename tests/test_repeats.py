"""``compare --repeats N``: the repeats' perturbation, the interval of a median, the
per-row shares and verdicts, checked against hand-computed values; and the command
end to end on the SISO case (eq. (36)), logs read back with the mcap library."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import PAPER_FIG3, cli

from ffotsmc_cli.analysis.repeats import Cell, repeat_table
from ffotsmc_cli.analysis.stats import median_interval, wilson_interval
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.run.repeats import start_override

ROOT = Path(__file__).resolve().parents[1]
IIWA = ROOT / "configs" / "sim-iiwa" / "assembly.toml"


# --- the interval of a median --------------------------------------------------------------------


def test_median_interval_of_twenty_values_is_the_6th_and_15th_order_statistics():
    # P(B <= 5) for B ~ Bin(20, 1/2) = (1 + 20 + 190 + 1140 + 4845 + 15504) / 2^20
    # = 21700 / 1048576 = 0.02069 <= 0.025, and P(B <= 6) = 0.0577 > 0.025: k = 6.
    values = [float(v) for v in range(20, 0, -1)]  # unsorted on purpose
    lo, hi, cov = median_interval(values)
    assert (lo, hi) == (6.0, 15.0)
    assert cov == pytest.approx(1 - 2 * 21700 / 2**20, abs=1e-15)


def test_median_interval_of_six_values_is_the_range_at_96_9_percent():
    assert median_interval([3.0, 1.0, 2.0, 6.0, 5.0, 4.0]) == (1.0, 6.0, 1 - 2 / 64)


def test_median_interval_below_six_values_is_the_range_with_its_smaller_coverage():
    lo, hi, cov = median_interval([2.0, 1.0, 3.0, 5.0, 4.0])
    assert (lo, hi, cov) == (1.0, 5.0, 1 - 2 / 32)  # 93.75 %, said in the table's title


def test_a_failed_run_is_inf_in_the_median_and_nan_is_refused():
    # Ten values, one failed: the median is still a number, the upper end is not.
    lo, hi, _ = median_interval([*range(1, 10), math.inf])
    assert (lo, hi) == (2.0, 9.0)  # k = 2 for n = 10 (P(B <= 1) = 11/1024)
    assert median_interval([1.0, math.inf, math.inf])[1] == math.inf
    with pytest.raises(ValueError):
        median_interval([1.0, math.nan])


# --- the perturbation of a repeat ----------------------------------------------------------------


def _values(override: str) -> list[float]:
    key, _, text = override.partition("=")
    return json.loads(text) if text.startswith("[") else [float(text)]


def test_each_repeat_starts_within_half_an_encoder_count_of_the_nominal_start():
    exp, _ = load_experiment(IIWA)
    nominal = [float(v) for v in exp.plant.initial_position]
    count = 2 * math.pi / 2**19  # the drive's 19-bit encoder
    starts = [_values(start_override(exp, r)) for r in range(20)]
    for s in starts:
        assert len(s) == 7
        assert all(abs(a - b) <= count / 2 for a, b in zip(s, nominal, strict=True))
    assert len({tuple(s) for s in starts}) == 20  # every repeat its own start
    assert start_override(exp, 3) == start_override(exp, 3)  # the same for every variant
    assert start_override(exp, 3, seed=1) != start_override(exp, 3)
    # The draws fill the count: not all on one side of the nominal start.
    offsets = [a - b for s in starts for a, b in zip(s, nominal, strict=True)]
    assert min(offsets) < -0.4 * count and max(offsets) > 0.4 * count


def test_the_siso_plant_of_eq_36_takes_its_start_as_one_number():
    exp, _ = load_experiment(PAPER_FIG3)
    ov = start_override(exp, 0)
    assert ov.startswith("plant.x0=") and "[" not in ov
    assert abs(float(ov.split("=")[1])) <= math.pi / 2**19


# --- shares and verdicts, by hand ------------------------------------------------------------------


def _table(per_repeat: list[dict[str, float]]):
    cols = list(per_repeat[0])
    return repeat_table(
        "mae",
        "MAE",
        cols,
        ["joint1"],
        {"joint1": "deg"},
        [{c: {"joint1": v} for c, v in rep.items()} for rep in per_repeat],
    )


def test_a_row_is_resolved_when_the_best_interval_lies_below_the_runner_ups():
    # Six repeats: the interval of each median is the range (96.9 %).
    reps = [{"FFOTSMCSPO": 1.0 + i / 100, "FOTSMCSPO": 2.0 + i / 100} for i in range(6)]
    s = _table(reps).summary("joint1")
    assert (s.best, s.runner_up, s.resolved) == ("FFOTSMCSPO", "FOTSMCSPO", True)
    assert (s.best_share["FFOTSMCSPO"].k, s.best_share["FFOTSMCSPO"].n) == (6, 6)
    assert (s.order_share.k, s.order_share.n) == (6, 6)
    assert s.order_share.interval == wilson_interval(6, 6)


def test_overlapping_intervals_leave_the_row_unresolved_whatever_the_medians():
    a = [1.0, 1.1, 1.2, 1.3, 1.4, 2.5]
    b = [1.35, 1.5, 1.6, 1.7, 1.8, 1.9]
    reps = [{"FFOTSMCSPO": x, "FOTSMCSPO": y} for x, y in zip(a, b, strict=True)]
    t = _table(reps)
    s = t.summary("joint1")
    assert s.best == "FFOTSMCSPO" and not s.resolved  # medians 1.25 < 1.65, ranges overlap
    # FFOTSMCSPO is lower in five of six repeats; the order FF < FOT holds in the same five.
    assert (s.best_share["FFOTSMCSPO"].k, s.order_share.k) == (5, 5)
    assert json.loads(json.dumps(t.to_json()))["rows"]["joint1"]["best"] is None  # no winner named


def test_a_diverged_repeat_ranks_last_and_loses_its_pairing():
    reps = [{"FFOTSMCSPO": 1.0, "FOTSMCSPO": 2.0} for _ in range(5)]
    reps.append({"FFOTSMCSPO": math.nan, "FOTSMCSPO": 2.0})  # FFOTSMCSPO diverged once
    t = _table(reps)
    s = t.summary("joint1")
    assert s.best_share["FFOTSMCSPO"].k == 5 and s.best_share["FOTSMCSPO"].k == 1
    assert s.order_share.k == 5  # the order fails where the first diverged
    cell: Cell = t.cells["FFOTSMCSPO"]["joint1"]
    assert cell.completed == 5 and cell.high == math.inf and cell.median == 1.0
    assert not s.resolved  # its interval reaches the failed run


def test_a_metric_that_does_not_apply_stays_a_dash():
    t = repeat_table(
        "settling", "settling", ["SMCSPO"], ["joint1"], {"joint1": "s"}, [{"SMCSPO": {"joint1": None}}] * 3
    )
    assert not t.cells["SMCSPO"]["joint1"].applies
    assert t.to_json()["medians"]["SMCSPO"]["joint1"] is None


# --- the command ------------------------------------------------------------------------------------


def test_compare_repeats_on_the_siso_case_end_to_end(tmp_path):
    from ffotsmc_cli.analysis.mae import candidate_from_log
    from ffotsmc_cli.logs import read_log

    common = ["--set", "run.duration_s=1.0", "--log-dir", str(tmp_path / "logs"), "-q"]
    cli(
        "compare", str(PAPER_FIG3), "--variants", "FFOTSMCSPO,TSMCSPO,PID", "--repeats", "3",
        "--format", "json", "--out", str(tmp_path / "t.json"), *common, check_rc=0,
    )  # fmt: skip
    out = json.loads((tmp_path / "t.json").read_text())
    assert out["repeats"] == 3
    assert set(out["mae"]) == {"FFOTSMCSPO", "TSMCSPO", "PID"}
    folder = next((tmp_path / "logs").iterdir())
    assert sorted(p.name for p in folder.iterdir()) == ["repeat-000", "repeat-001", "repeat-002"]
    for v in out["mae"]:
        logged = []
        for r in range(3):
            log = read_log(folder / f"repeat-{r:03d}" / f"{v}.mcap")
            assert log.status == "completed"
            logged.append(candidate_from_log(log).mae["joint1"])
        assert out["mae_repeats"]["values"][v]["joint1"] == logged  # every repeat's MAE, from its log
        assert out["mae"][v]["joint1"] == sorted(logged)[1]  # the median of three
        assert out["mae_ci"][v]["joint1"] == [min(logged), max(logged)]
        assert len(set(logged)) == 3  # the starts differ, so do the runs
    # The finished folder gives the same tables without rerunning.
    again = json.loads(cli("compare", str(folder), "--format", "json", check_rc=0).stdout)
    assert (again["repeats"], again["mae"], again["mae_ci"]) == (3, out["mae"], out["mae_ci"])
    # The paired starts: every variant of a repeat started at the same x0.
    x0 = {
        read_log(folder / "repeat-001" / f"{v}.mcap").config_text.split("plant.x0=")[1].split("\n")[0]
        for v in out["mae"]
    }
    assert len(x0) == 1
    # One repeat rerun from its log gives its MAE to the bit.
    rerun = tmp_path / "rerun.mcap"
    cli(
        "run",
        "--from-log",
        str(folder / "repeat-002" / "TSMCSPO.mcap"),
        "--log",
        str(rerun),
        "-q",
        check_rc=0,
    )
    assert (
        candidate_from_log(read_log(rerun)).mae["joint1"]
        == out["mae_repeats"]["values"]["TSMCSPO"]["joint1"][2]
    )
    md = cli(
        "compare",
        str(PAPER_FIG3),
        "--variants",
        "FFOTSMCSPO,TSMCSPO",
        "--repeats",
        "2",
        *common,
        "--format",
        "markdown",
    )
    assert md.returncode == 0, md.stderr
    assert (
        "median [interval] of 2 repeats" in md.stdout and "(fewer than six repeats: the range)" in md.stdout
    )
    assert "resolved" in md.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--repeats", "0"], "--repeats: expected 1 to"),
        (["--repeats", "2", "--spawn"], "--repeats: the live view"),
    ],
)
def test_bad_repeats_are_one_line(tmp_path, args, message):
    proc = cli("compare", str(PAPER_FIG3), *args, "--log-dir", str(tmp_path))
    assert proc.returncode == 2 and message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())  # refused before any run


def test_repeats_of_finished_logs_are_refused(tmp_path):
    proc = cli("compare", str(tmp_path / "a.mcap"), "--repeats", "3")
    assert proc.returncode == 2 and "--repeats: takes one experiment config" in proc.stderr


def test_a_folder_without_repeats_is_one_line(tmp_path):
    proc = cli("compare", str(tmp_path))
    assert proc.returncode == 2 and "holds no repeat-NNN folders" in proc.stderr
