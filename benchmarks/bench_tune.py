"""Benchmark: tuning throughput, trials per minute on the SISO case with 1 and 2 workers.

    python benchmarks/bench_tune.py [--trials 40] [--duration 5.0]

Tunes SMCSPO on configs/siso/paper-fig3.toml (eq. (36); --duration seconds of
control time per trial, the default space) with a fresh SQLite study each time:
once with one worker (the runs in this process) and once with two (the sweep's
forked pool, two trials asked at once). Prints trials per minute for each, the
speed-up, and the cost of Optuna itself per trial (ask + tell + storage, from the
1-worker wall time less the runs' own wall time). Not a test: numbers depend on
the machine and its load.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ffotsmc_cli.config.experiment import read_document  # noqa: E402
from ffotsmc_cli.config.overrides import Override  # noqa: E402
from ffotsmc_cli.tune.objective import Objective  # noqa: E402
from ffotsmc_cli.tune.space import default_space  # noqa: E402
from ffotsmc_cli.tune.study import TuneSpec, run_study  # noqa: E402

BASE = ROOT / "configs" / "siso" / "paper-fig3.toml"


def timed(trials: int, duration: float, jobs: int, tmp: Path) -> tuple[float, float]:
    spec = TuneSpec(
        BASE,
        "SMCSPO",
        default_space(read_document(BASE)[0]["controller"]),
        [Override("run.duration_s", "=", duration)],
        Objective(),
        trials,
        0,
        f"bench-{jobs}",
        f"sqlite:///{tmp / f'bench-{jobs}.db'}",
    )
    t0 = time.perf_counter()
    out = run_study(spec, jobs=jobs)
    wall = time.perf_counter() - t0
    runs = sum(float(t.user_attrs.get("wall_s", 0.0)) for t in out.study.trials)
    return wall, runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--duration", type=float, default=5.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        w1, runs1 = timed(args.trials, args.duration, 1, tmp)
        w2, _ = timed(args.trials, args.duration, 2, tmp)
    per_min = [args.trials / w * 60 for w in (w1, w2)]
    print(f"SISO paper-fig3, SMCSPO, {args.duration:g} s of control time per trial, {args.trials} trials")
    print(f"1 worker   {per_min[0]:7.1f} trials/min  ({w1:.1f} s)")
    print(f"2 workers  {per_min[1]:7.1f} trials/min  ({w2:.1f} s), speed-up {w1 / w2:.2f}x")
    print(f"Optuna + setup per trial (1 worker): {(w1 - runs1) / args.trials * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
