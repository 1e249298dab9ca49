"""``ffotsmc sweep``: points, paired runs, the SQLite rows, the local pool against a real
Dask ``LocalCluster`` on 127.0.0.1, dead workers, SIGKILL and --resume, bad sweep files,
and the report's statistics against numbers computed by hand."""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, cli
from ffotsmc_cli.config import ConfigError
from ffotsmc_cli.sweep import load_sweep, run_sweep
from ffotsmc_cli.sweep.report import build_report, render_report
from ffotsmc_cli.sweep.store import ResultStore

BASE = (ROOT / "configs" / "siso" / "paper-fig3.toml").as_posix()
#: Columns that may differ between executors (who ran it, when, how long).
VOLATILE = {"wall_s", "log_path", "worker", "attempts", "finished_utc"}


def sweep_file(
    tmp_path: Path,
    *,
    duration: float = 0.2,
    samples: int = 3,
    variants: str = '["SMCSPO", "FFOTSMCSPO"]',
    extra: str = "",
) -> Path:
    p = tmp_path / "sw.toml"
    p.write_text(
        f"""
[sweep]
name = "t"
base = "{BASE}"
variants = {variants}
samples = {samples}
seed = 5

[set]
"run.duration_s" = {duration}

[[axis]]
key = "plant.x0"
values = [0.0, 0.01]

[[axis]]
key = "plant.m"
op = "scale"
distribution = "uniform"
low = 0.8
high = 1.2

[[axis]]
key = "perturbation.encoder_noise_rad"
distribution = "choice"
values = [0.0, 1e-5]
{extra}
"""
    )
    return p


def rows(path: Path) -> list[dict]:
    db = sqlite3.connect(path)
    cur = db.execute("SELECT * FROM runs ORDER BY point, variant")
    names = [d[0] for d in cur.description]
    out = [{k: v for k, v in zip(names, r, strict=True) if k not in VOLATILE} for r in cur]
    db.close()
    return out


def test_points_are_the_grid_times_the_draws_and_paired(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path, samples=4))
    pts = sweep.points()
    assert len(pts) == sweep.n_points == 2 * 4
    assert [p.params["plant.x0"] for p in pts] == [0.0] * 4 + [0.01] * 4
    # the random block is drawn once: the same m factors at every grid value
    assert [p.params["plant.m (x)"] for p in pts[:4]] == [p.params["plant.m (x)"] for p in pts[4:]]
    assert all(0.8 <= p.params["plant.m (x)"] <= 1.2 for p in pts)
    assert len({p.seed for p in pts}) == len(pts)
    # stable: the same file gives the same points
    assert [p.overrides for p in load_sweep(sweep_file(tmp_path, samples=4)).points()] == [
        p.overrides for p in pts
    ]


def test_local_pool_and_dask_localcluster_give_the_same_rows(tmp_path: Path) -> None:
    from distributed import LocalCluster

    sweep = load_sweep(sweep_file(tmp_path))
    run_sweep(sweep, tmp_path / "local.sqlite", jobs=2, progress=False)
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        # through the command line, as a user would against a running scheduler
        cli(
            "sweep",
            str(sweep.path),
            "--out",
            str(tmp_path / "dask.sqlite"),
            "--scheduler",
            cluster.scheduler_address,
            "-q",
            check_rc=0,
        )
    local, dask = rows(tmp_path / "local.sqlite"), rows(tmp_path / "dask.sqlite")
    assert len(local) == sweep.n_points * 2
    assert local == dask  # bit for bit, every MAE and peak column
    assert all(r["status"] == "completed" for r in local)
    # the paired runs: each point's variants share one seed
    by_point: dict[int, set[int]] = {}
    for r in local:
        by_point.setdefault(r["point"], set()).add(r["seed"])
    assert all(len(s) == 1 for s in by_point.values())


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(c) for c in text]
    return out


def _count(path: Path) -> int:
    if not path.exists():
        return 0
    try:
        db = sqlite3.connect(path, timeout=5)
        n = db.execute("SELECT count(*) FROM runs").fetchone()[0]
        db.close()
        return n
    except sqlite3.OperationalError:
        return 0


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_rows(path: Path, n: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    t0 = time.monotonic()
    while _count(path) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def test_a_local_worker_killed_mid_sweep_loses_no_row(tmp_path: Path) -> None:
    out = tmp_path / "r.sqlite"
    proc = _start(["sweep", str(sweep_file(tmp_path, duration=4.0)), "--out", str(out), "-j", "2", "-q"])
    _wait_rows(out, 2, proc)
    victims = _children(proc.pid)
    assert victims
    os.kill(victims[0], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    got = rows(out)
    assert len(got) == 12 and {(r["point"], r["variant"]) for r in got} == {
        (p, v) for p in range(6) for v in ("SMCSPO", "FFOTSMCSPO")
    }
    assert all(r["status"] == "completed" for r in got)
    db = sqlite3.connect(out)
    assert db.execute("SELECT max(attempts) FROM runs").fetchone()[0] == 2  # the killed run, given again


def test_a_dask_worker_killed_mid_sweep_loses_no_row(tmp_path: Path) -> None:
    from distributed import Client, LocalCluster

    sweep = load_sweep(sweep_file(tmp_path, duration=4.0))
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        out = tmp_path / "d.sqlite"
        result: dict = {}
        th = threading.Thread(
            target=lambda: result.update(
                o=run_sweep(sweep, out, scheduler=cluster.scheduler_address, progress=False)
            )
        )
        th.start()
        t0 = time.monotonic()
        while _count(out) < 2 and time.monotonic() - t0 < 120:
            time.sleep(0.05)
        with Client(cluster.scheduler_address) as client:
            pids = client.run(os.getpid)
        os.kill(next(iter(pids.values())), signal.SIGKILL)
        th.join(timeout=300)
    assert not th.is_alive()
    got = rows(out)
    assert len(got) == 12 and all(r["status"] == "completed" for r in got), [
        (r["status"], r["reason"]) for r in got
    ]


def test_resume_after_sigkill_completes_with_no_duplicate(tmp_path: Path) -> None:
    out = tmp_path / "r.sqlite"
    spec = sweep_file(tmp_path, duration=4.0)
    proc = _start(["sweep", str(spec), "--out", str(out), "-j", "2", "-q"])
    _wait_rows(out, 3, proc)
    workers = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = _count(out)
    assert 3 <= before < 12
    time.sleep(0.5)
    assert not [
        w
        for w in workers
        if Path(f"/proc/{w}").exists() and "zombie" not in Path(f"/proc/{w}/status").read_text()
    ], "workers outlived the parent"
    r = cli("sweep", str(spec), "--out", str(out), "-q")
    assert r.returncode == 2 and "exists" in r.stderr  # never replaced by accident
    r = cli("sweep", str(spec), "--out", str(out), "--resume", "-q", check_rc=0)
    assert f"resumed    {before} runs were already done" in r.stdout
    got = rows(out)
    assert len(got) == 12 == len({(x["point"], x["variant"]) for x in got})


@pytest.mark.parametrize(
    "edit, words",
    [
        ('[[axis]]\nkey = "controller.lamda1"\nvalues = [1.0]', "controller.lamda1: unknown key"),
        ('[[axis]]\nkey = "plant.v0"\nvalues = []', "axis[3].values"),
        ('[[axis]]\nkey = "plant.v0"\ndistribution = "gaussian"\nmean = 0', "unknown 'gaussian'"),
        ('[[axis]]\nkey = "plant.v0"\ndistribution = "uniform"\nlow = 1\nhigh = 0', "low must be below high"),
        (
            '[[axis]]\nkey = "plant.v0"\ndistribution = "normal"\nmean = 0',
            "axis[3].std: required key is missing",
        ),
        ('[[axis]]\nkey = "plant.v0"\nvalue = [1]', "axis[3].value: unknown key"),
        ('[[axis]]\nkey = "plant.x0"\nvalues = [0.1]', "swept by more than one axis"),
    ],
)
def test_bad_sweep_files_are_one_line_and_exit_2(tmp_path: Path, edit: str, words: str) -> None:
    spec = sweep_file(tmp_path, extra=edit)
    r = cli("sweep", str(spec), "--out", str(tmp_path / "x.sqlite"), check_rc=2)
    assert r.stderr.count("\n") == 1 and words in r.stderr, r.stderr
    assert not (tmp_path / "x.sqlite").exists()


def test_zero_samples_bad_variant_and_wrong_kind_of_file(tmp_path: Path) -> None:
    for kw, words in (({"samples": 0}, "sweep.samples"), ({"variants": '["SMC"]'}, "unknown variant")):
        r = cli("sweep", str(sweep_file(tmp_path, **kw)), "--out", str(tmp_path / "x.sqlite"), check_rc=2)
        assert r.stderr.count("\n") == 1 and words in r.stderr.lower(), r.stderr
    r = cli("sweep", "siso/paper-fig3", "--out", str(tmp_path / "x.sqlite"), check_rc=2)
    assert "not a sweep file" in r.stderr
    r = cli("run", str(sweep_file(tmp_path)), check_rc=2)
    assert "is a sweep file" in r.stderr
    r = cli("sweep", "report", str(sweep_file(tmp_path)), check_rc=2)
    assert "not a sweep results file" in r.stderr


def test_report_statistics_match_a_hand_computation(tmp_path: Path) -> None:
    """Median, paired win rate and geometric-mean ratio recomputed from the rows."""
    sweep = load_sweep(sweep_file(tmp_path, samples=4, variants='["SMCSPO", "TSMCSPO", "FFOTSMCSPO"]'))
    out = tmp_path / "r.sqlite"
    run_sweep(sweep, out, jobs=2, progress=False)
    store = ResultStore.open_existing(out)
    rep = build_report(store)
    mae = {(r["point"], r["variant"]): r["mae"]["joint1"] for r in store.runs()}
    ff = np.array([mae[(p, "FFOTSMCSPO")] for p in range(8)])
    s = np.array([mae[(p, "SMCSPO")] for p in range(8)])
    t = np.array([mae[(p, "TSMCSPO")] for p in range(8)])
    n, med, lo, hi = rep.medians["FFOTSMCSPO"]["joint1"]
    assert n == 8 and med == pytest.approx(np.median(ff)) and lo <= med <= hi
    n, win, ratio, lo, hi = rep.pairs[("FFOTSMCSPO", "SMCSPO")]["joint1"]
    assert win == pytest.approx(np.mean(ff < s))
    assert ratio == pytest.approx(math.exp(np.mean(np.log(ff / s)))) and lo <= ratio <= hi
    holds = np.mean((ff < t) & (t < s))
    assert rep.ranking["joint1"] == (8, pytest.approx(holds))
    data = json.loads(render_report(rep, "json"))
    assert data["ranking_holds"]["all rows"]["share"] == pytest.approx(holds)
    md = render_report(rep, "markdown")
    assert "| FFOTSMCSPO | SMCSPO | joint1 | 8 |" in md
    store.close()
    r = cli("sweep", "report", str(out), "--format", "csv", "--plot", str(tmp_path / "p.png"), check_rc=0)
    assert r.stdout.startswith("kind,variant,other,row") and (tmp_path / "p.png").stat().st_size > 1000


def test_sweep_of_a_hardware_config_is_refused(tmp_path: Path) -> None:
    spec = tmp_path / "hw.toml"
    spec.write_text(
        f'[sweep]\nname = "hw"\nbase = "{(ROOT / "configs" / "can" / "emulated-iiwa.toml").as_posix()}"\n'
        '[[axis]]\nkey = "controller.lambda1"\nvalues = [5.0, 10.0]\n'
    )
    with pytest.raises(ConfigError, match="hardware plant"):
        run_sweep(load_sweep(spec), tmp_path / "x.sqlite", progress=False)


@pytest.mark.parametrize("sig, rc", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_the_sweep_keeps_its_rows_and_leaves_no_worker(
    tmp_path: Path, sig: int, rc: int
) -> None:
    out = tmp_path / "r.sqlite"
    proc = _start(["sweep", str(sweep_file(tmp_path, duration=4.0)), "--out", str(out), "-j", "2", "-q"])
    _wait_rows(out, 2, proc)
    workers = _children(proc.pid)
    t0 = time.monotonic()
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == rc, (stdout, stderr)
    assert time.monotonic() - t0 < 20
    assert "continue with --resume" in stderr, (stdout, stderr)
    kept = rows(out)
    assert 2 <= len(kept) < 12 and all(r["status"] == "completed" for r in kept)
    assert not [w for w in workers if Path(f"/proc/{w}").exists()]
