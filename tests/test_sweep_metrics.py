"""Metrics beside the MAE in sweeps (``[sweep] metrics``) and ``sweep report --metric``:
every stored value is the metric of the run's own log (analysis/metrics.py), read back
with the mcap library, and the report's median is the median of those values."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
from conftest import PAPER_FIG3, cli

from ffotsmc_cli.analysis.metrics import run_rows
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.sweep.store import ResultStore


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("sweep-metrics")
    spec = d / "s.toml"
    spec.write_text(
        f"""
[sweep]
name = "metrics"
base = "{PAPER_FIG3}"
variants = ["FFOTSMCSPO", "SMCSPO", "PID"]
metrics = ["chattering", "effort"]  # chattering: both measures

[set]
"run.duration_s" = 0.6
"controller.orders.fr.beta" = 1.0
"controller.orders.fr.alpha" = 0.8
"controller.orders.fr.r1" = 1.0
"controller.orders.fr.r2" = 1.0

[[axis]]
key = "plant.x0"
values = [0.01, 0.02, 0.03]
"""
    )
    out = d / "r.sqlite"
    cli("sweep", str(spec), "--out", str(out), "--keep-logs", str(d / "logs"), "-q", check_rc=0)
    return {"dir": d, "out": out}


def test_every_stored_metric_is_that_of_the_runs_log(swept):
    store = ResultStore.open_existing(swept["out"])
    try:
        runs = store.runs()
    finally:
        store.close()
    assert len(runs) == 9
    for r in runs:
        log = read_log(r["log_path"])
        want = run_rows(log, ["chattering", "chattering_hf", "effort"])
        for m in ("chattering", "chattering_hf", "effort"):
            assert r["metrics"][m] == pytest.approx(want[m], rel=0, abs=0), (m, r["point"], r["variant"])


def test_sweep_report_takes_any_recorded_metric(swept):
    rep = json.loads(
        cli("sweep", "report", str(swept["out"]), "--metric", "effort", "--format", "json", check_rc=0).stdout
    )
    assert rep["metric"] == "effort" and rep["units"]["joint1"] == "N m"
    store = ResultStore.open_existing(swept["out"])
    try:
        vals = [r["metrics"]["effort"]["joint1"] for r in store.runs() if r["variant"] == "PID"]
    finally:
        store.close()
    assert rep["median_mae"]["PID"]["joint1"]["median"] == statistics.median(vals)
    text = cli("sweep", "report", str(swept["out"]), "--metric", "chattering_hf", check_rc=0).stdout
    assert "Median chattering_hf" in text


def test_a_metric_the_sweep_did_not_record_is_one_line(swept):
    for metric, message in (("settling", "did not record settling"), ("jerk", "--metric: expected one of")):
        proc = cli("sweep", "report", str(swept["out"]), "--metric", metric)
        assert proc.returncode == 2 and message in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_the_trade_off_plot_draws_every_run(swept, tmp_path: Path):
    png = tmp_path / "v.png"
    cli(
        "sweep",
        "report",
        str(swept["out"]),
        "--metric",
        "chattering",
        "--versus",
        "mae",
        "--plot",
        str(png),
        check_rc=0,
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    proc = cli("sweep", "report", str(swept["out"]), "--versus", "mae")
    assert proc.returncode == 2 and "--versus: draws a plot" in proc.stderr
