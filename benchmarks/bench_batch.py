"""Benchmark: batched MuJoCo runs (run/batch.py) against the engine's limit and the per-run path.

    python benchmarks/bench_batch.py [--draws 4] [--threads 1,2] [--duration 37.5] [--no-cli]

The task is configs/sim-iiwa-mujoco/assembly.toml (the 37.5 s assembly task, two
physics sub-steps per 2 ms tick), the study the five variants times K Monte-Carlo
draws (payload, encoder noise, friction, as configs/sweeps/sim-iiwa-montecarlo.toml
draws them), N = 5 K runs. Each row is one way of running those N simulations;
aggregate real-time factor = N x duration / wall, and microseconds per
simulation-tick = wall / (N x ticks):

* bare ``Batch``: the same model, N simulations, two sub-steps per tick, with a
  trivial compiled PD law over (N, 7) writing ``qfrc_applied`` between steps,
  holding the start pose (no sensors, controller, check or log): the engine's
  cost for arms held still; and the same law tracking the task's reference
  (its target the reference of each tick): the engine's cost for arms that make
  the task's motion, the bare loop of this task;
* the study's physics alone: the same N simulations (their own perturbed models
  and starts) stepped with the torques their runs applied, read from their logs,
  no controller: the engine's cost for this study's torques;
* the constraint solver's mean iterations (``solver_niter`` after the last
  sub-step of each tick, untimed passes) under the bare loop that tracks the
  reference and under the study's own torques: what makes the engine's share
  of the study dearer than the bare loop's;
* ``run_batch``: the N runs in one batch in this process (the rows' path of a
  sweep without kept logs: no per-tick records), loop wall as the runs report it,
  and start to end (set-up of the N sessions included);
* ``sweep``: ``run_sweep`` of the same points on the local pool with 2 workers,
  in batches (one per worker) and per run (``--batch 1``), start to end.

Then, unless ``--no-cli``, ``ffotsmc compare --variants all`` of the config (the
default: the five runs shared between two worker processes, one batch each;
``--no-batch``: a worker process per run; ``-j 1``: one batch in one process)
against one ``ffotsmc run`` of it, each a new process, start to exit, logs
written, best of ``--repeat`` (default 3) each, taking turns.
Prints a markdown table. Not a test: numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from ffotsmc_cli.config import load_experiment  # noqa: E402
from ffotsmc_cli.config.overrides import parse_overrides  # noqa: E402
from ffotsmc_cli.jit import kernel  # noqa: E402

CONFIG = ROOT / "configs" / "sim-iiwa-mujoco" / "assembly.toml"
VARIANTS = ["SMCSPO", "TSMCSPO", "FOSMCSPO", "FOTSMCSPO", "FFOTSMCSPO"]


def sweep_file(tmp: Path, draws: int, duration: float) -> Path:
    p = tmp / "mc.toml"
    p.write_text(
        f"""
[sweep]
name = "bench-batch"
base = "{CONFIG.as_posix()}"
variants = "all"
samples = {draws}
seed = 2026

[set]
"run.duration_s" = {duration}

[[axis]]
key = "plant.payload_kg"
distribution = "uniform"
low = 0.0
high = 3.0

[[axis]]
key = "perturbation.encoder_noise_rad"
distribution = "uniform"
low = 0.0
high = 2e-5

[[axis]]
key = "plant.actuator.viscous"
op = "scale"
distribution = "uniform"
low = 0.5
high = 1.5

[[axis]]
key = "plant.actuator.coulomb"
op = "scale"
distribution = "uniform"
low = 0.5
high = 1.5
"""
    )
    return p


@kernel
def _pd(
    qpos: np.ndarray, qvel: np.ndarray, target: np.ndarray, kp: np.ndarray, kd: np.ndarray, out: np.ndarray
) -> None:
    """tau = kp (q_d - q) - kd qd per simulation and joint: the trivial law of the bare loop."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = kp[j] * (target[j] - qpos[i, j]) - kd[j] * qvel[i, j]


def bare_batch(nsim: int, threads: int, ticks: int, track: bool = False, count: bool = False) -> float:
    """Wall time of ``ticks`` ticks of N simulations under the PD law (s): holding the
    start pose, or with ``track`` following the task's reference. With ``count``, untimed:
    the constraint solver's mean iterations in the last sub-step of a tick."""
    import mujoco
    from mujoco.batch import Batch

    from ffotsmc_cli.plants.base import make_plant

    exp, _ = load_experiment(CONFIG)
    arm = make_plant(exp.plant, exp.run.sample_time_s)
    n = arm.n_joints
    b = Batch(arm.model, nsim, threads, persistent=True)
    for i in range(nsim):
        mujoco.mj_getState(arm.model, arm.data, b.state[i], mujoco.mjtState.mjSTATE_INTEGRATION)
    vel = mujoco.mjtStage.mjSTAGE_VEL
    b.forward(None, vel)
    qpos, qvel, qfrc = b.bind("qpos"), b.bind("qvel"), b.bind("qfrc_applied")
    b.bind("xpos")  # the end effector, as the runs read it
    target = arm.true_state()[0].copy()
    targets = np.broadcast_to(target, (ticks, n))
    if track:
        from ffotsmc_cli.run.setup import make_trajectory, planned_samples, sample_reference

        traj = make_trajectory(exp)
        targets = sample_reference(traj, planned_samples(exp, traj), exp.run.sample_time_s)[0][:ticks]
    kp, kd = np.full(n, 400.0), np.full(n, 40.0)
    tau = np.zeros((nsim, n))
    targets = np.ascontiguousarray(targets)
    _pd(qpos[:, :n], qvel[:, :n], targets[0], kp, kd, tau)  # compiled before the clock starts
    substeps = arm.substeps
    niter, its = b.bind("solver_niter"), 0
    t0 = time.perf_counter()
    for k in range(ticks):
        _pd(qpos[:, :n], qvel[:, :n], targets[k], kp, kd, tau)
        qfrc[:, :n] = tau
        b.step(None, substeps, vel)
        if count:
            its += int(niter[:, 0].sum())
    return its / (ticks * nsim) if count else time.perf_counter() - t0


def study_batch(spec: Path, threads: int) -> tuple[float, float, int]:
    """The sweep's N runs in one batch here: (loop wall, start-to-end wall, N)."""
    from ffotsmc_cli.run.batch import run_batch

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = run_batch(study_runs(spec, Path(tmp), log_ticks=False), threads=threads)
    total = time.perf_counter() - t0
    bad = [r for r in out if isinstance(r, BaseException) or r.status != "completed"]
    if bad:
        raise SystemExit(f"bench: a run did not complete: {bad[0]}")
    return max(r.wall_s for r in out), total, len(out)


def study_runs(spec: Path, folder: Path, log_ticks: bool) -> list:
    """The sweep's N runs as ``BatchRun`` s, logs in ``folder``."""
    from ffotsmc_cli.run.batch import BatchRun
    from ffotsmc_cli.sweep import load_sweep

    sweep = load_sweep(spec)
    runs = []
    for p in sweep.points():
        exp, text = load_experiment(sweep.base, p.overrides)
        for v in sweep.variants:
            path = folder / f"{p.index}-{v}.mcap"
            runs.append(BatchRun(exp, text, v, path, overwrite=True, log_ticks=log_ticks))
    return runs


def replay_physics(spec: Path, threads: int, tmp: Path, count: bool = False) -> float:
    """The engine's share of the same study: the N runs once with their logs (untimed),
    then the same N simulations (each its own perturbed model and start, as the runs
    had them) stepped in ``threads`` one-thread batches side by side with no
    controller at all, each tick's joint torque read from its log (the torque the
    drive applied: no external torque in this study). The same physics on the same
    states, so its wall time is what the engine alone costs this study. With
    ``count``, untimed: the solver's mean iterations, as :func:`bare_batch` counts them."""
    import threading

    import mujoco
    from mujoco.batch import Batch

    from ffotsmc_cli.logs import read_log
    from ffotsmc_cli.run.batch import _arm_of, run_batch, split
    from ffotsmc_cli.run.setup import prepare

    runs = study_runs(spec, tmp, log_ticks=True)
    done = run_batch(runs, threads=threads)
    taus = [np.ascontiguousarray(read_log(r.log_path).data["tau"]) for r in done]
    sessions = [prepare(r.exp, r.config_text, r.variant, log_path=tmp / f"replay-{i}.mcap", overwrite=True)
                for i, r in enumerate(runs)]  # fmt: skip
    arms = [_arm_of(s.plant) for s in sessions]
    n, ticks, substeps = arms[0].n_joints, taus[0].shape[0], arms[0].substeps
    vel = mujoco.mjtStage.mjSTAGE_VEL
    walls, its = [], []

    def part(ids: list[int]) -> None:
        b = Batch(arms[ids[0]].model, len(ids), 1, persistent=True)
        b.set_models([arms[i].model for i in ids])
        for j, i in enumerate(ids):
            mujoco.mj_getState(arms[i].model, arms[i].data, b.state[j], mujoco.mjtState.mjSTATE_INTEGRATION)
        b.forward(None, vel)
        qfrc, niter, total = b.bind("qfrc_applied"), b.bind("solver_niter"), 0
        tau = np.stack([taus[i] for i in ids], axis=1)  # (ticks, nsim, n)
        t0 = time.perf_counter()
        for k in range(ticks):
            qfrc[:, :n] = tau[k]
            b.step(None, substeps, vel)
            if count:
                total += int(niter[:, 0].sum())
        walls.append(time.perf_counter() - t0)
        its.append(total)
        del qfrc, niter, b

    workers = [threading.Thread(target=part, args=(g,)) for g in split([ticks] * len(arms), threads)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    for s in sessions:
        s.finish("completed", "")
        s.plant.close()
    return sum(its) / (ticks * len(arms)) if count else max(walls)


def study_sweep(spec: Path, tmp: Path, batch: int | None, jobs: int) -> tuple[float, int]:
    from ffotsmc_cli.sweep import load_sweep, run_sweep

    out = tmp / f"sweep-{batch}-{jobs}.sqlite"
    t0 = time.perf_counter()
    o = run_sweep(load_sweep(spec), out, jobs=jobs, progress=False, batch=batch, force=True)
    return time.perf_counter() - t0, o.ran


def cli_wall(args: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ffotsmc_cli.cli", *args], cwd=cwd, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=4, help="Monte-Carlo draws K (N = 5 K runs)")
    ap.add_argument("--threads", default="1,2", help="the batches' threads, a comma list")
    ap.add_argument("--duration", type=float, default=37.5, help="seconds of each run (37.5: the task)")
    ap.add_argument("--no-cli", action="store_true", help="skip the compare / run processes")
    ap.add_argument("--repeat", type=int, default=3, help="times each process is timed (best kept)")
    a = ap.parse_args()
    exp, _ = load_experiment(CONFIG, parse_overrides([f"run.duration_s={a.duration}"]))
    h = exp.run.sample_time_s
    ticks = round(a.duration / h)
    nsim = 5 * a.draws
    rows: list[tuple[str, float, int]] = []  # (what, wall s, simulations)
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        spec = sweep_file(tmp, a.draws, a.duration)
        from ffotsmc_cli.run.setup import warm_up_for

        warm_up_for(exp)
        for th in (int(x) for x in a.threads.split(",")):
            rows.append((f"bare `Batch` + compiled PD, {th} thread(s)", bare_batch(nsim, th, ticks), nsim))
            rows.append(
                (f"bare `Batch` + compiled PD tracking the task's reference, {th} thread(s)",
                 bare_batch(nsim, th, ticks, track=True), nsim)
            )  # fmt: skip
            rows.append(
                (f"the study's physics alone (logged torques replayed), {th} thread(s)",
                 replay_physics(spec, th, tmp), nsim)
            )  # fmt: skip
            loop, total, n = study_batch(spec, th)
            rows.append((f"`run_batch`, {th} thread(s): the loop", loop, n))
            rows.append((f"`run_batch`, {th} thread(s): set-up included", total, n))
        iterations = (bare_batch(nsim, 2, ticks, track=True, count=True), replay_physics(spec, 2, tmp, count=True))
        wall, n = study_sweep(spec, tmp, None, 2)
        rows.append(("`sweep`, local pool, 2 workers, batches (default)", wall, n))
        wall, n = study_sweep(spec, tmp, 1, 2)
        rows.append(("`sweep`, local pool, 2 workers, `--batch 1` (per run)", wall, n))
        cli_rows = []
        if not a.no_cli:
            logs = tmp / "logs"
            compare = ["compare", str(CONFIG), "--variants", "all", "-q", "--log-dir", str(logs)]
            commands = [
                ("`ffotsmc run` (1 run)",
                 ["run", str(CONFIG), "-q", "--log", str(tmp / "run.mcap"), "--force"]),
                ("`ffotsmc compare --variants all` (5 runs, 2 worker processes, one batch each: the default)",
                 compare),
                ("`ffotsmc compare --variants all --no-batch` (5 runs, a worker process per run)",
                 [*compare, "--no-batch"]),
                ("`ffotsmc compare --variants all -j 1` (5 runs, one batch in one process)",
                 [*compare, "-j", "1"]),
            ]  # fmt: skip
            best = [float("inf")] * len(commands)
            for _ in range(a.repeat):
                for i, (_, args) in enumerate(commands):
                    best[i] = min(best[i], cli_wall(args, ROOT))
            cli_rows = [(what, wall) for (what, _), wall in zip(commands, best, strict=True)]
    print(f"N = {nsim} simulations of {a.duration:g} s ({ticks} ticks), CPUs: {os.cpu_count()}\n")
    print("| what | wall s | us per simulation-tick | aggregate real-time factor |")
    print("|---|---|---|---|")
    for what, wall, n in rows:
        print(f"| {what} | {wall:.2f} | {wall / (n * ticks) * 1e6:.1f} | {n * a.duration / wall:.0f}x |")
    print(
        f"\nMuJoCo's constraint solver, mean iterations in the last sub-step of a tick: {iterations[0]:.2f} "
        f"for the bare loop tracking the reference, {iterations[1]:.2f} for the study's own torques"
    )
    if cli_rows:
        print("\n| process, start to exit | wall s |")
        print("|---|---|")
        for what, wall in cli_rows:
            print(f"| {what} | {wall:.2f} |")
        ratios = [w / cli_rows[0][1] for _, w in cli_rows[1:]]
        print(f"\ncompare / run: {ratios[0]:.2f}x; --no-batch {ratios[1]:.2f}x; -j 1 {ratios[2]:.2f}x")


if __name__ == "__main__":
    main()
