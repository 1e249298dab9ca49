"""Runs in a MuJoCo batch (``run/batch.py``) give exactly the numbers of single runs.

Every simulation of a batch is compared with an ``ffotsmc run`` of the same
point (``run_experiment``, the single run's path): every logged signal, the end
effector and the MAE and peak tables equal to the bit (only ``compute_s``, a wall
time, differs), its status and reason the same. The points differ in controller
(SPO variants, PID, ADRC), in perturbation (noise, delay, external torque,
payload and link mass: the generic tick and a model of its own), in torque limit
(the clipped path), and one of them leaves its tracking bound early (it stops,
the others go on); batches of 1 and of several simulations, on 1 and 2 threads.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import ROOT
from ffotsmc_cli.config import load_experiment
from ffotsmc_cli.config.overrides import parse_overrides
from ffotsmc_cli.logs import read_log
from ffotsmc_cli.logs.schema import TICK_TOPIC
from ffotsmc_cli.run import run_experiment
from ffotsmc_cli.run.batch import BatchRun, run_batch
from test_sweep import rows as _rows  # the sweep tests' rows, less what differs between runs

CONFIG = ROOT / "configs" / "sim-iiwa-mujoco" / "assembly.toml"
SHORT = ["run.duration_s=0.3"]
PERTURBED = [
    "perturbation.seed=7",
    "perturbation.encoder_noise_rad=2e-5",
    "perturbation.delay_samples=1",
    'perturbation.external_torque={kind = "random", std = 0.5, bandwidth_hz = 20}',
    "plant.payload_kg=1.5",
    "plant.link_mass_scale=1.1",
]
#: (variant, overrides): the points of the batch.
POINTS = [
    ("FFOTSMCSPO", []),
    ("PID", ["plant.actuator.torque_limit=[320, 33, 176, 176, 110, 40, 40]"]),
    ("ADRC", PERTURBED),
    ("TSMCSPO", ["perturbation.seed=8", "perturbation.encoder_noise_rad=1e-5", "plant.payload_kg=0.5"]),
    ("SMCSPO", ["limits.tracking_error_max=1e-4"]),  # leaves its bound within a few ticks
    (
        "FOTSMCSPO",
        [
            "perturbation.seed=9",
            "perturbation.encoder_noise_rad=1e-5",
            "perturbation.velocity_noise_rad_s=1e-3",
            'perturbation.external_torque={kind = "random", std = 0.5, bandwidth_hz = 20}',
        ],
    ),
]


def _point(variant: str, sets: list[str]) -> tuple:
    exp, text = load_experiment(CONFIG, parse_overrides([*SHORT, *sets]))
    return exp, text, variant


def _same_run(single, single_log, batched, batched_log) -> None:
    assert batched.status == single.status
    assert batched.reason == single.reason
    assert batched.samples == single.samples
    assert batched.mae == single.mae
    assert batched.peak == single.peak
    a, b = read_log(single_log), read_log(batched_log)
    assert set(a.data) == set(b.data)
    for name in a.data:
        if name != "compute_s":
            np.testing.assert_array_equal(a.data[name], b.data[name], err_msg=name)
    assert a.end["status"] == b.end["status"]
    assert _other_topics(single_log) == _other_topics(batched_log)


def _other_topics(path) -> list[tuple]:  # noqa: ANN001
    """Every message of the log but the ticks' (whose compute time differs), in file order:
    the joint states and the Foxglove topics, with their times and bytes."""
    with open(path, "rb") as f:
        return [
            (ch.topic, m.sequence, m.log_time, m.publish_time, m.data)
            for _, ch, m in make_reader(f).iter_messages(log_time_order=False)
            if ch.topic != TICK_TOPIC
        ]


@pytest.fixture
def one_start_time(monkeypatch):  # noqa: ANN001, ANN201
    """Every run starts at the same wall time, so that the logs' times and stamps agree."""
    monkeypatch.setattr(time, "time_ns", lambda: 1_766_000_000_000_000_000)


@pytest.mark.parametrize("threads", [1, 2])
def test_every_simulation_of_a_batch_is_the_single_run_to_the_bit(threads, tmp_path, one_start_time):
    points = [_point(v, sets) for v, sets in POINTS]
    singles = [
        run_experiment(exp, text, variant=v, log_path=tmp_path / f"s{i}.mcap", progress=False)
        for i, (exp, text, v) in enumerate(points)
    ]
    assert singles[4].status == "diverged" and singles[0].status == "completed"
    runs = [BatchRun(exp, text, v, tmp_path / f"b{i}.mcap") for i, (exp, text, v) in enumerate(points)]
    batched = run_batch(runs, threads=threads)
    for i, (s, b) in enumerate(zip(singles, batched, strict=True)):
        assert not isinstance(b, BaseException), b
        _same_run(s, tmp_path / f"s{i}.mcap", b, tmp_path / f"b{i}.mcap")


def test_a_batch_of_one_is_the_single_run(tmp_path, one_start_time):
    exp, text, v = _point("ADRC", PERTURBED)
    single = run_experiment(exp, text, variant=v, log_path=tmp_path / "s.mcap", progress=False)
    (batched,) = run_batch([BatchRun(exp, text, v, tmp_path / "b.mcap")], threads=1)
    _same_run(single, tmp_path / "s.mcap", batched, tmp_path / "b.mcap")


def test_a_run_that_cannot_start_is_its_own_failure(tmp_path):
    """A log file that exists keeps one run from starting; the others run."""
    exp, text, _ = _point("PID", [])
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"")
    out = run_batch([BatchRun(exp, text, "PID", taken), BatchRun(exp, text, "PID", tmp_path / "ok.mcap")])
    assert isinstance(out[0], FileExistsError)
    assert out[1].status == "completed"


@pytest.mark.parametrize("jobs", [1, 2])
def test_compare_of_a_mujoco_config_runs_batches_with_the_per_run_logs(jobs, tmp_path, one_start_time):
    """``compare`` of a MuJoCo config runs its variants in batches by default: with one
    job one batch in this process, with two the variants shared between two worker
    processes, one batch each. Each variant's log holds what the per-run path
    (``--no-batch``) writes (the metadata too, but for the time, process and machine
    of the run), and the results are the same."""
    from ffotsmc_cli.run.compare import run_variants

    exp, text, _ = _point("FFOTSMCSPO", [])
    names = ["SMCSPO", "FFOTSMCSPO", "PID"]
    per_run = run_variants(exp, text, names, log_dir=tmp_path / "a", jobs=1, progress=False, batch=False)
    batched = run_variants(exp, text, names, log_dir=tmp_path / "b", jobs=jobs, progress=False)
    assert [r.variant for r in batched.results] == names
    timing = {"started_utc", "pid", "provenance"}
    notes = []
    for a, b in zip(per_run.results, batched.results, strict=True):
        _same_run(a, a.log_path, b, b.log_path)
        la, lb = read_log(a.log_path), read_log(b.log_path)
        assert "batch" not in la.end
        notes.append(lb.end["batch"])
        assert {k: v for k, v in la.meta.items() if k not in timing} == {
            k: v for k, v in lb.meta.items() if k not in timing
        }
    if jobs == 1:
        assert notes == ["3 simulations on 1 thread (mujoco.batch)"] * 3
    else:  # SMCSPO and PID in one worker's batch, FFOTSMCSPO in the other's
        assert notes == [
            "2 simulations on 1 thread (mujoco.batch)",
            "1 simulation on 1 thread (mujoco.batch)",
            "2 simulations on 1 thread (mujoco.batch)",
        ]
        pids = [read_log(r.log_path).meta["pid"] for r in batched.results]
        assert pids[0] == pids[2] != pids[1]


def _mujoco_sweep(tmp_path, samples: int = 3, extra: str = "") -> object:
    from ffotsmc_cli.sweep import load_sweep

    p = tmp_path / "sw.toml"
    p.write_text(
        f"""
[sweep]
name = "mj"
base = "{CONFIG.as_posix()}"
variants = ["SMCSPO", "FFOTSMCSPO", "PID"]
samples = {samples}
seed = 11
{extra}

[set]
"run.duration_s" = 0.2

[[axis]]
key = "plant.payload_kg"
distribution = "uniform"
low = 0.0
high = 3.0

[[axis]]
key = "perturbation.encoder_noise_rad"
distribution = "choice"
values = [0.0, 1e-5]

[[axis]]
key = "plant.actuator.coulomb"
op = "scale"
distribution = "uniform"
low = 0.5
high = 1.5
"""
    )
    return load_sweep(p)


def test_a_mujoco_sweep_in_batches_writes_the_rows_of_single_runs(tmp_path):
    """The sweep's points in batches on the local pool (the automatic size: one batch per
    worker; and ``--batch 4``, batches that cut across points) give the rows of the
    per-run path to the bit; a resumed sweep runs only what has no row, in batches too."""
    from ffotsmc_cli.sweep import run_sweep

    sweep = _mujoco_sweep(tmp_path)
    run_sweep(sweep, tmp_path / "single.sqlite", jobs=2, progress=False, batch=1)
    run_sweep(sweep, tmp_path / "auto.sqlite", jobs=2, progress=False, keep_logs=tmp_path / "logs")
    ends = [read_log(p).end["batch"] for p in sorted((tmp_path / "logs").glob("*.mcap"))]
    assert len(ends) == 9 and all(
        e.startswith(("5 simulations on 1 thread ", "4 simulations on 1 thread ")) for e in ends
    )
    run_sweep(sweep, tmp_path / "four.sqlite", jobs=1, progress=False, batch=4)
    single = _rows(tmp_path / "single.sqlite")
    assert len(single) == 9 and all(r["status"] == "completed" for r in single)
    assert _rows(tmp_path / "auto.sqlite") == single
    assert _rows(tmp_path / "four.sqlite") == single


def test_a_mujoco_tuning_runs_its_trials_in_a_batch_with_the_numbers_of_single_runs(tmp_path):
    """``tune --batch 4``: four trials asked at once and run as one batch; each trial's
    MAE table is that of a single run of its gains."""
    from ffotsmc_cli.tune.objective import Objective
    from ffotsmc_cli.tune.space import Param
    from ffotsmc_cli.tune.study import TuneSpec, run_study

    fixed = parse_overrides(["run.duration_s=0.2"])
    spec = TuneSpec(
        CONFIG, "FOSMCSPO", [Param("controller.k1", 2.0, 40.0, log=True)], fixed, Objective(), 4, 3,
        "mj", f"sqlite:///{tmp_path / 'mj.db'}",
    )  # fmt: skip
    out = run_study(spec, batch=4)
    trials = out.study.trials
    assert len(trials) == 4 and all(t.value is not None for t in trials)
    for t in trials:
        exp, text = load_experiment(
            CONFIG, parse_overrides(["run.duration_s=0.2", *t.user_attrs["overrides"]])
        )
        single = run_experiment(
            exp, text, variant="FOSMCSPO", log_path=tmp_path / f"t{t.number}.mcap", progress=False
        )
        assert t.user_attrs["mae"] == single.mae


def test_a_perturbation_without_extra_delay_runs_the_compiled_tick(tmp_path):
    """Noise and external torque are drawn up front and run in the compiled tick (the
    bit-identity test above covers its numbers); extra delay runs the generic one."""
    from ffotsmc_cli.run.batch import _Sim
    from ffotsmc_cli.run.setup import prepare

    for i, (sets, compiled) in enumerate(((POINTS[5][1], True), (PERTURBED, False), ([], True))):
        exp, text, v = _point("PID", sets)
        sim = _Sim(prepare(exp, text, v, log_path=tmp_path / f"{i}.mcap"))
        assert (sim.compiled is not None) is compiled
        if compiled:  # noisy or with an external torque, where the config perturbs
            assert bool(sim._pert[3] or sim._pert[5]) is bool(sets)
        sim.session.finish("interrupted", "test")
        sim.session.plant.close()


def test_no_batch_outlives_its_runs(tmp_path):
    """The batch (and its thread pool) is freed when run_batch returns, not left to the
    garbage collector: collected in a forked child (a sweep's pool worker), where the
    pool's threads do not exist, it would hang that child. No object the collector
    tracks holds an array of the batch's memory afterwards."""
    import gc

    from mujoco import _batch

    def of_batch(a: object) -> bool:
        while a is not None:
            if isinstance(a, _batch.Batch):
                return True
            a = getattr(a, "base", None) if isinstance(a, np.ndarray) else None
        return False

    exp, text, _ = _point("PID", ["run.duration_s=0.02"])
    gc.collect()
    gc.disable()
    try:
        run_batch([BatchRun(exp, text, "PID", tmp_path / f"{i}.mcap") for i in range(2)], threads=2)
        held = []
        for o in gc.get_objects():
            try:
                if isinstance(o, dict) and any(
                    type(v) is np.ndarray and of_batch(v) for v in list(o.values())
                ):
                    held.append(o)
            except ReferenceError:  # a dead weak proxy among some other module's values
                continue
    finally:
        gc.enable()
    assert held == []


@pytest.mark.parametrize(
    "sig,code,jobs", [(signal.SIGINT, 130, 1), (signal.SIGTERM, 143, 1), (signal.SIGTERM, 143, 2)]
)
def test_a_signal_ends_every_run_of_a_batched_compare_with_its_log_closed(tmp_path, sig, code, jobs):
    """SIGINT or SIGTERM to ``compare`` of a MuJoCo config ends every run "interrupted",
    each log closed, and the exit code says which signal it was: with ``-j 1`` (one
    batch, one process) all at the same tick, with ``-j 2`` (a batch in each of two
    worker processes) each where its worker stopped."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "ffotsmc_cli.cli", "compare", str(CONFIG), "--variants", "SMCSPO,PID",
         "--set", "run.duration_s=600", "-j", str(jobs), "--log-dir", str(tmp_path / "logs"), "-q",
         "--format", "json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while sum(p.stat().st_size for p in tmp_path.glob("logs/*/*.mcap")) < 2_000_000:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr
    logs = sorted(tmp_path.glob("logs/*/*.mcap"))
    assert [p.stem for p in logs] == ["PID", "SMCSPO"]
    ends = [read_log(p) for p in logs]
    assert all(log.status == "interrupted" and log.end["reason"].startswith(sig.name) for log in ends)
    assert all(log.samples > 0 for log in ends)
    # every tick the run made is in its log, those its block held back at the stop too
    assert all(log.samples == int(log.end["reason"].split(" after ")[1].split()[0]) for log in ends)
    if jobs == 1:
        assert ends[0].samples == ends[1].samples


def test_a_mujoco_sweep_on_dask_runs_batches_with_the_rows_of_single_runs(tmp_path):
    """On a Dask cluster a task is a batch of runs; the rows are the per-run path's."""
    from distributed import LocalCluster

    from ffotsmc_cli.sweep import run_sweep

    sweep = _mujoco_sweep(tmp_path, samples=2)
    run_sweep(sweep, tmp_path / "single.sqlite", jobs=1, progress=False, batch=1)
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        run_sweep(sweep, tmp_path / "dask.sqlite", scheduler=cluster.scheduler_address, progress=False,
                  batch=4, keep_logs=tmp_path / "logs")  # fmt: skip
    assert _rows(tmp_path / "dask.sqlite") == _rows(tmp_path / "single.sqlite")
    ends = sorted(read_log(p).end["batch"] for p in (tmp_path / "logs").glob("*.mcap"))
    assert (
        ends
        == ["2 simulations on 1 thread (mujoco.batch)"] * 2 + ["4 simulations on 1 thread (mujoco.batch)"] * 4
    )


def test_a_batched_sweep_with_metrics_stores_those_of_single_runs(tmp_path):
    """Metrics beside the MAE come from each run's log: a batch logs the ticks of the
    runs that need them, and the stored values are those of the per-run path."""
    from ffotsmc_cli.sweep import run_sweep

    sweep = _mujoco_sweep(tmp_path, samples=2, extra='metrics = ["chattering", "effort"]')
    run_sweep(sweep, tmp_path / "single.sqlite", jobs=1, progress=False, batch=1)
    run_sweep(sweep, tmp_path / "batch.sqlite", jobs=1, progress=False, batch=6)
    single = _rows(tmp_path / "single.sqlite")
    assert single and all(r["metrics"] for r in single)
    assert _rows(tmp_path / "batch.sqlite") == single


def test_threads_share_the_runs_by_their_ticks():
    """T threads run T one-thread batches side by side (``run/batch.py``), each of about
    the same number of ticks: the longest run first, each to the least loaded batch."""
    from ffotsmc_cli.run.batch import split

    assert split([100] * 5, 2) == [[0, 2, 4], [1, 3]]
    assert split([300, 100, 100, 100], 2) == [[0], [1, 2, 3]]
    assert split([10, 10], 4) == [[0], [1]]  # never an empty batch
    assert split([7, 7, 7], 1) == [[0, 1, 2]]
    groups = split([50, 40, 30, 20, 10, 5], 3)
    assert sorted(i for g in groups for i in g) == list(range(6))
    assert [sum([50, 40, 30, 20, 10, 5][i] for i in g) for g in groups] == [55, 50, 50]


def test_repeats_of_a_mujoco_config_run_in_batches_with_the_numbers_of_single_runs(tmp_path):
    """``compare --repeats`` of a MuJoCo config runs its repeats in batches (in the worker
    processes); every repeat's result is that of a single run of its config."""
    from ffotsmc_cli.run.repeats import run_repeats, start_override

    names = ["SMCSPO", "PID"]
    done = run_repeats(CONFIG, SHORT, names, 2, seed=5, log_dir=tmp_path / "logs", jobs=2, progress=False)
    assert len(done.results) == 2 and not done.not_run
    base, _ = load_experiment(CONFIG, parse_overrides(SHORT))
    for r, got in enumerate(done.results):
        exp, text = load_experiment(CONFIG, parse_overrides([*SHORT, start_override(base, r, 5)]))
        for res in got:
            log = tmp_path / "s.mcap"
            single = run_experiment(exp, text, variant=res.variant, log_path=log, progress=False)
            log.unlink()
            assert (res.status, res.samples, res.mae, res.peak) == (
                single.status, single.samples, single.mae, single.peak
            )
            assert read_log(res.log_path).end["batch"].endswith("(mujoco.batch)")
