"""Benchmark: the full 7-DOF simulated experiment with complete logging.

    python benchmarks/bench_sim7.py [--repeats 3] [--variant FFOTSMCSPO]

Runs configs/sim-iiwa/assembly.toml (the paper's 37.5 s assembly task, 18,750
samples at 2 ms, on the simulated iiwa with its actuator model) exactly as
`ffotsmc run` does -- MCAP log of every tick, end effector included -- and
prints the real-time factor (DESIGN.md target: >= 50x), best of --repeats on
this shared machine; then the same run with one physics step per period and
with the actuator model's matrices rebuilt every period, and a per-tick
breakdown of where the time goes (backend, controller, log writer, each
replayed alone from the run's log). Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ffotsmc_cli.run.setup import make_controller, make_lockstep_plant as make_backend  # noqa: E402
from ffotsmc_cli.config import Experiment, load_experiment  # noqa: E402
from ffotsmc_cli.logs import LogWriter, read_log  # noqa: E402
from ffotsmc_cli.run import run_experiment  # noqa: E402

CONFIG = ROOT / "configs" / "sim-iiwa" / "assembly.toml"


def with_plant(exp: Experiment, **plant) -> Experiment:
    p = exp.plant.model_copy(update=plant)
    return exp.model_copy(update={"plant": p})


def best_rtf(exp: Experiment, text: str, variant: str, repeats: int, tmp: Path) -> tuple[float, float, str]:
    best, status = 0.0, ""
    wall = 0.0
    for i in range(repeats):
        gc.collect()
        res = run_experiment(
            exp, text, variant=variant, log_path=tmp / f"run{i}.mcap", progress=False, overwrite=True
        )
        status = f"{res.status}, {res.samples} samples"
        if res.real_time_factor > best:
            best, wall = res.real_time_factor, res.wall_s
    return best, wall, status


def breakdown(exp: Experiment, variant: str, log_path: Path, tmp: Path) -> dict[str, float]:
    """Mean per-tick cost (us) of each part, each timed alone over the whole run.

    The parts are replayed from a finished run's log: the backend gets the
    logged torques (the simulation is deterministic, so it retraces the same
    motion), the controller the logged measurements and references, the log
    writer the logged ticks. Means, not medians: the mass-matrix refresh and the
    log's chunk compression happen every few ticks and belong to the cost.
    """
    log = read_log(log_path)
    d = log.data
    N = log.samples
    h = exp.run.sample_time_s
    pc = time.perf_counter
    out = {}
    gc.disable()
    try:
        backend = make_backend(exp)
        try:
            tau = d["tau"]
            t0 = pc()
            for k in range(N):
                backend.measure()
                backend.end_effector()
                backend.apply(tau[k])
            out["backend (measure + end_effector + apply)"] = (pc() - t0) / N
        finally:
            backend.close()
        ctrl = make_controller(exp, variant)
        x, xd, xr, xddr = d["x"], d["xdot"], d["x_d"], d["xddot_d"]
        t0 = pc()
        for k in range(N):
            ctrl.step(x[k], xd[k], xr[k], xddr[k])
        out["controller step"] = (pc() - t0) / N
        names = (
            "x",
            "xdot",
            "x_d",
            "xdot_d",
            "xddot_d",
            "e",
            "s",
            "u",
            "tau",
            "x1_hat",
            "x2_hat",
            "x3_hat",
            "psi_hat",
        )
        cols = [d[nm] for nm in names]
        ee, ee_d = d["ee"], d["ee_d"]
        writer = LogWriter(
            tmp / "replay.mcap",
            n_joints=log.n_joints,
            with_ee=True,
            metadata={},
            config_text="",
            start_time_ns=time.time_ns(),
        )
        t0 = pc()
        for k in range(N):
            writer.write(k, k * h, [c[k] for c in cols], ee[k], ee_d[k], h, 1e-5, 0.0, False)
        writer.finish("completed")
        out["log writer"] = (pc() - t0) / N
    finally:
        gc.enable()
    out = {k: v * 1e6 for k, v in out.items()}
    out["sum of the parts"] = sum(out.values())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", default="FFOTSMCSPO")
    args = ap.parse_args()
    exp, text = load_experiment(CONFIG)
    print(f"config {CONFIG.relative_to(ROOT)}, variant {args.variant}, best of {args.repeats}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cases = [
            (f"shipped (substeps {exp.plant.substeps}, actuator model)", exp),
            ("the same with substeps 1", with_plant(exp, substeps=1)),
            ("the same with the model matrices every period", with_plant(exp, mass_matrix_period=1)),
        ]
        print(f"{'case':48s} {'RTF':>7s} {'wall s':>7s} {'us/tick':>8s}  status")
        shipped_us = 0.0
        for label, e in cases:
            rtf, wall, status = best_rtf(e, text, args.variant, args.repeats, tmp)
            shipped_us = shipped_us or 1e6 * exp.run.sample_time_s / rtf
            print(f"{label:48s} {rtf:6.1f}x {wall:7.2f} {1e6 * exp.run.sample_time_s / rtf:8.1f}  {status}")
        print("\nper-tick mean cost of the shipped case, each part replayed alone (us):")
        parts = breakdown(exp, args.variant, tmp / "run0.mcap", tmp)
        for part, us in parts.items():
            print(f"  {part:44s} {us:6.1f}")
        print(
            f"  {'the loop around them (best run - sum)':44s} {shipped_us - parts['sum of the parts']:6.1f}"
        )
        print("  target for >= 50x: 40 us per tick for everything")


if __name__ == "__main__":
    main()
