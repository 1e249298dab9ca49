"""Sweeps and tuning: bounded workers, nothing lost or silently mixed, no hang on a Dask
scheduler that is lost, silent or has no worker.

Every server here listens on 127.0.0.1 and is stopped by the test. No assertion is on
time; the timeouts only catch a hang.
"""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import cli
from test_sweep import _children, _count, _start, _wait_rows, rows, sweep_file

from ffotsmc_cli.sweep.runner import JOBS_PER_CPU, max_jobs

CPUS = os.cpu_count() or 1


def _one_error_line(r: subprocess.CompletedProcess | tuple[str, str]) -> str:
    stderr = r.stderr if isinstance(r, subprocess.CompletedProcess) else r[1]
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


# --- bounded workers ----------------------------------------------------------------------------


def test_jobs_above_the_cap_is_refused_before_anything_starts(tmp_path: Path) -> None:
    spec = sweep_file(tmp_path)
    too_many = str(max_jobs() + 1)
    out = tmp_path / "r.sqlite"
    r = cli("sweep", str(spec), "--out", str(out), "-j", too_many, "-q")
    assert r.returncode == 2 and f"at most {JOBS_PER_CPU * CPUS}" in _one_error_line(r)
    assert not out.exists()
    r = cli("tune", "siso/paper-fig3", "--trials", "2", "-j", too_many, "--out", str(tmp_path / "b.toml"))
    assert r.returncode == 2 and "--jobs" in _one_error_line(r)


def test_a_sweep_starts_no_more_workers_than_runs(tmp_path: Path) -> None:
    """--jobs (within the cap) larger than the runs: one worker per run, not --jobs."""
    jobs = min(max_jobs(), 12)
    spec = sweep_file(tmp_path, duration=4.0, samples=1, variants='["SMCSPO"]')  # 2 points, 2 runs
    out = tmp_path / "r.sqlite"
    proc = _start(["sweep", str(spec), "--out", str(out), "-j", str(jobs), "-q"])
    most = 0
    try:
        while proc.poll() is None:
            most = max(most, len(_children(proc.pid)))
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert 1 <= most <= 2, most
    assert len(rows(out)) == 2


def test_tune_forks_its_pool_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Several batches of trials on one pool: the pool's executor is made once."""
    import concurrent.futures

    from ffotsmc_cli.cli import app
    from typer.testing import CliRunner

    made: list[int] = []
    real = concurrent.futures.ProcessPoolExecutor

    class Counting(real):  # type: ignore[misc, valid-type]
        def __init__(self, *a, **k) -> None:  # noqa: ANN002, ANN003
            made.append(k.get("max_workers"))
            super().__init__(*a, **k)

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", Counting)
    out = tmp_path / "best.toml"
    res = CliRunner().invoke(
        app,
        [
            "tune", "siso/paper-fig3", "--trials", "6", "-j", "2", "--set", "run.duration_s=0.2",
            "--storage", f"sqlite:///{tmp_path / 's.db'}", "--out", str(out), "-q",
        ],
    )  # fmt: skip
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    assert made == [2], made


# --- never silently wrong -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "extra, key",
    [
        ('[[axis]]\nkey = "perturbation.seed"\nvalues = [1, 2]', "perturbation.seed"),
        ('[[axis]]\nkey = "controller.variant"\nvalues = ["TSMC"]', "controller.variant"),
    ],
)
def test_sweeping_a_key_the_runner_sets_is_refused(tmp_path: Path, extra: str, key: str) -> None:
    r = cli("sweep", str(sweep_file(tmp_path, extra=extra)), "--out", str(tmp_path / "r.sqlite"), "-q")
    line = _one_error_line(r)
    assert r.returncode == 2 and key in line and "set by the sweep itself" in line


def test_a_fixed_set_of_the_seed_is_refused(tmp_path: Path) -> None:
    spec = sweep_file(tmp_path)
    spec.write_text(spec.read_text().replace("[set]\n", '[set]\n"perturbation.seed" = 3\n'))
    r = cli("sweep", str(spec), "--out", str(tmp_path / "r.sqlite"), "-q")
    assert r.returncode == 2 and "perturbation.seed" in _one_error_line(r)


def test_resume_after_the_base_config_changed_is_refused(tmp_path: Path) -> None:
    base = tmp_path / "base.toml"
    base.write_text((Path(__file__).parents[1] / "configs" / "siso" / "paper-fig3.toml").read_text())
    spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO"]')
    spec.write_text(spec.read_text().replace(spec.read_text().split('base = "')[1].split('"')[0], str(base)))
    out = tmp_path / "r.sqlite"
    cli("sweep", str(spec), "--out", str(out), "-q", check_rc=0)
    with sqlite3.connect(out) as db:
        db.execute("DELETE FROM runs WHERE point = 1")
    base.write_text(base.read_text().replace("lambda1 = 10.0", "lambda1 = 12.0"))
    r = cli("sweep", str(spec), "--out", str(out), "--resume", "-q")
    assert r.returncode == 2 and "changed since" in _one_error_line(r)
    assert len(rows(out)) == 1


def test_two_resumes_of_one_file_do_not_both_run(tmp_path: Path) -> None:
    """While one sweep writes a results file, a --resume (or a --force) of it is refused:
    both would run every run still missing."""
    spec = sweep_file(tmp_path, duration=4.0, samples=100)  # 400 runs: still running below
    out = tmp_path / "r.sqlite"
    first = _start(["sweep", str(spec), "--out", str(out), "-j", "2", "-q"])
    try:
        _wait_rows(out, 1, first)
        for flag in ("--resume", "--force"):
            r = cli("sweep", str(spec), "--out", str(out), flag, "-q")
            assert r.returncode == 2 and "another sweep is writing" in _one_error_line(r), flag
        assert first.poll() is None, "the first sweep ended before the test was done"
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130
    # once it has ended, the file is free again
    from ffotsmc_cli.sweep.store import ResultStore

    ResultStore.open_existing(out, lock=True).close()


def _sweep_in_process(args: list[str]):  # noqa: ANN202 - typer's Result
    from typer.testing import CliRunner

    from ffotsmc_cli.cli import app

    return CliRunner().invoke(app, ["sweep", *args])


def test_a_sweep_whose_every_run_crashed_exits_non_zero(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """Every run fails to write its log (as in an unwritable --keep-logs folder); the
    forked workers inherit the patched writer."""
    import ffotsmc_cli.run

    def read_only(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(ffotsmc_cli.run, "run_experiment", read_only)
    spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO"]')
    res = _sweep_in_process([str(spec), "--out", str(tmp_path / "r.sqlite"), "-j", "2", "-q"])
    assert res.exit_code == 1, (res.stdout, res.stderr)
    assert "every run crashed" in _one_error_line(("", res.stderr))
    assert {r["status"] for r in rows(tmp_path / "r.sqlite")} == {"crashed"}


def test_a_run_lost_to_a_killed_worker_makes_the_sweep_fail(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """Point 0's worker is killed by a signal every time it runs it: that run is written
    as failed (after the retries), and the sweep says so and exits non-zero."""
    import ffotsmc_cli.sweep.runner as runner

    real = runner._run_task

    def killed_on_point_0(task):  # noqa: ANN001, ANN202
        if task.point == 0:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(task)

    monkeypatch.setattr(runner, "_run_task", killed_on_point_0)
    spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO"]')
    out = tmp_path / "r.sqlite"
    res = _sweep_in_process([str(spec), "--out", str(out), "-j", "2", "-q"])
    assert res.exit_code == 1, (res.stdout, res.stderr)
    assert "crashed or could not be run" in _one_error_line(("", res.stderr))
    by_point = {r["point"]: r for r in rows(out)}
    assert by_point[0]["status"] == "failed" and "worker process died" in by_point[0]["reason"]


def test_a_reused_keep_logs_folder_keeps_both_sweeps(tmp_path: Path) -> None:
    spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO"]')
    logs = tmp_path / "logs"
    a, b = tmp_path / "a.sqlite", tmp_path / "b.sqlite"
    cli("sweep", str(spec), "--out", str(a), "--keep-logs", str(logs), "-q", check_rc=0)
    first = {r["point"]: Path(r["log_path"]) for r in _log_rows(a)}
    before = {p: q.read_bytes() for p, q in first.items()}
    cli("sweep", str(spec), "--out", str(b), "--keep-logs", str(logs), "-q", check_rc=0)
    second = {r["point"]: Path(r["log_path"]) for r in _log_rows(b)}
    assert set(first.values()).isdisjoint(second.values())
    assert {p: q.read_bytes() for p, q in first.items()} == before
    assert len(list(logs.iterdir())) == 4


def _log_rows(path: Path) -> list[dict]:
    with sqlite3.connect(path) as db:
        return [{"point": p, "log_path": lp} for p, lp in db.execute("SELECT point, log_path FROM runs")]


def test_report_never_replaces_a_picture_and_leaves_other_sqlite_files_alone(tmp_path: Path) -> None:
    spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO", "FFOTSMCSPO"]')
    out = tmp_path / "r.sqlite"
    cli("sweep", str(spec), "--out", str(out), "-q", check_rc=0)
    png = tmp_path / "p.png"
    png.write_bytes(b"mine")
    r = cli("sweep", "report", str(out), "--plot", str(png))
    assert r.returncode == 2 and "exists" in _one_error_line(r)
    assert png.read_bytes() == b"mine"
    cli("sweep", "report", str(out), "--plot", str(png), "--force", check_rc=0)
    assert png.read_bytes()[:4] == b"\x89PNG"
    # someone else's SQLite file: refused, and left exactly as it was
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE notes (body TEXT)")
        db.execute("INSERT INTO notes VALUES ('keep me')")
    db.close()
    before = other.read_bytes()
    for args in (
        ["sweep", "report", str(other)],
        ["sweep", str(spec), "--out", str(other), "--resume", "-q"],
    ):
        r = cli(*args)
        assert r.returncode == 2 and "not a sweep results file" in _one_error_line(r)
        assert other.read_bytes() == before
        assert not Path(f"{other}-wal").exists() and not Path(f"{other}-shm").exists()


# --- Dask: lost, silent, without workers ---------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True
    )


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=30)


@pytest.fixture
def scheduler() -> Iterator[tuple[str, subprocess.Popen]]:
    port = _free_port()
    proc = _dask(
        "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"
    )
    address = f"tcp://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        assert proc.poll() is None and time.monotonic() < deadline, "the scheduler did not start"
        time.sleep(0.1)
    try:
        yield address, proc
    finally:
        _stop(proc)


def _worker(address: str) -> subprocess.Popen:
    return _dask(
        "distributed.cli.dask_worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
        "--host", "127.0.0.1", "--death-timeout", "20",
    )  # fmt: skip


def test_a_lost_scheduler_records_no_unrun_run_and_resume_runs_them(
    tmp_path: Path, scheduler: tuple[str, subprocess.Popen]
) -> None:
    address, sched = scheduler
    worker = _worker(address)
    try:
        spec = sweep_file(tmp_path, duration=4.0)
        out = tmp_path / "r.sqlite"
        proc = _start(["sweep", str(spec), "--out", str(out), "--scheduler", address, "-q"])
        _wait_rows(out, 1, proc, timeout=240)
        sched.kill()  # the scheduler is lost mid-sweep
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        _stop(worker)
    assert proc.returncode == 1, (stdout, stderr)
    assert "lost the Dask scheduler" in _one_error_line((stdout, stderr)) and "--resume" in stderr
    kept = rows(out)
    assert 1 <= len(kept) < 12 and all(r["status"] == "completed" for r in kept), kept
    r = cli("sweep", str(spec), "--out", str(out), "--resume", "-q", check_rc=0)
    assert f"resumed    {len(kept)} runs were already done" in r.stdout
    assert len(rows(out)) == 12


def test_no_worker_is_given_up_and_sigint_acts_at_once(
    tmp_path: Path, scheduler: tuple[str, subprocess.Popen], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The bound shortened (waits.py), so that giving up is seen without waiting 45 s
    # twice; the SIGINT below comes well before it.
    monkeypatch.setenv("FFOTSMC_LOST_AFTER_S", "8")
    address, _ = scheduler
    spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO"]')
    # SIGINT while waiting for a worker that never comes: stops, as it does locally
    out = tmp_path / "a.sqlite"
    proc = _start(["sweep", str(spec), "--out", str(out), "--scheduler", address, "-q"])
    deadline = time.monotonic() + 120
    while not out.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    time.sleep(2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, (stdout, stderr)
    assert "continue with --resume" in stderr and "Traceback" not in stderr
    # left alone, it gives up with one line, the runs pending
    r = cli("sweep", str(spec), "--out", str(out), "--resume", "--scheduler", address, "-q", timeout=240)
    assert r.returncode == 1 and "no Dask worker" in _one_error_line(r)
    assert _count(out) == 0
    # tune alike: its trial in flight is not counted, the study continues on the next call
    storage = f"sqlite:///{tmp_path / 's.db'}"
    tune = ["tune", "siso/paper-fig3", "--trials", "2", "--scheduler", address, "--storage", storage]
    r = cli(*tune, "--set", "run.duration_s=0.2", "--out", str(tmp_path / "b.toml"), "-q", timeout=240)
    assert r.returncode == 1 and "no Dask worker" in _one_error_line(r)
    assert not (tmp_path / "b.toml").exists()


def test_a_silent_scheduler_is_given_up_with_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A server on 127.0.0.1 that accepts connections and never answers (the bound
    shortened from 20 s to 4 s: waits.py)."""
    monkeypatch.setenv("FFOTSMC_CONNECT_TIMEOUT_S", "4")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:
                continue

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    try:
        address = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        spec = sweep_file(tmp_path, samples=1, variants='["SMCSPO"]')
        out = tmp_path / "r.sqlite"
        r = cli("sweep", str(spec), "--out", str(out), "--scheduler", address, "-q", timeout=120)
        assert r.returncode == 2 and "no answer" in _one_error_line(r)
        assert not out.exists()  # nothing was started
        r = cli(
            "tune", "siso/paper-fig3", "--trials", "2", "--scheduler", address,
            "--storage", f"sqlite:///{tmp_path / 's.db'}", "--out", str(tmp_path / "b.toml"), timeout=120,
        )  # fmt: skip
        assert r.returncode == 2 and "no answer" in _one_error_line(r)
    finally:
        stop.set()
        th.join(timeout=5)
        for c in held:
            c.close()
        srv.close()
