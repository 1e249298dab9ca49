"""Benchmark: sweep throughput and the per-run overhead of a sweep against a bare run.

    python benchmarks/bench_sweep.py [--draws 20]

Runs configs/sweeps/siso-montecarlo.toml (cut to --draws draws, five variants
each) three ways: the local pool with 1 and with 2 workers, and a Dask
``LocalCluster`` of 2 worker processes on 127.0.0.1 (its start-up timed apart).
Prints runs per minute for each. Then the overhead: the same experiments run one
after the other in this process with ``run_experiment`` (what ``ffotsmc run`` does
after start-up, log included) against the 1-worker sweep of them, per run
(target: under 5 %). Not a test: numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ffotsmc_cli.config import load_experiment  # noqa: E402
from ffotsmc_cli.run import run_experiment  # noqa: E402
from ffotsmc_cli.sweep import load_sweep, run_sweep  # noqa: E402

SWEEP = ROOT / "configs" / "sweeps" / "siso-montecarlo.toml"


def cut(draws: int, tmp: Path) -> Path:
    text = SWEEP.read_text().replace("samples = 40", f"samples = {draws}")
    text = text.replace('base = "../siso/paper-fig3.toml"', f'base = "{(ROOT / "configs/siso/paper-fig3.toml").as_posix()}"')
    p = tmp / "sweep.toml"
    p.write_text(text)
    return p


def timed_sweep(spec: Path, out: Path, **kw: object) -> tuple[float, int]:
    sweep = load_sweep(spec)
    t0 = time.perf_counter()
    o = run_sweep(sweep, out, progress=False, **kw)  # type: ignore[arg-type]
    return time.perf_counter() - t0, o.ran


def bare(spec: Path, tmp: Path) -> tuple[float, int]:
    """The same runs, one after the other, in this process."""
    sweep = load_sweep(spec)
    t0 = time.perf_counter()
    n = 0
    for p in sweep.points():
        exp, text = load_experiment(sweep.base, p.overrides)
        for v in sweep.variants:
            run_experiment(exp, text, variant=v, log_path=tmp / "bare.mcap", progress=False, overwrite=True)
            n += 1
    return time.perf_counter() - t0, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        spec = cut(args.draws, tmp)
        print(f"SISO Monte-Carlo: {args.draws} draws x 5 variants, 2 s of control time per run")
        rows = []
        for jobs in (1, 2):
            wall, n = timed_sweep(spec, tmp / f"local{jobs}.sqlite", jobs=jobs)
            rows.append((f"local pool, {jobs} worker{'s' if jobs > 1 else ''}", wall, n))
        from distributed import LocalCluster

        t0 = time.perf_counter()
        with LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
        ) as cluster:
            start = time.perf_counter() - t0
            wall, n = timed_sweep(spec, tmp / "dask.sqlite", scheduler=cluster.scheduler_address)
        rows.append((f"Dask LocalCluster, 2 workers (start-up {start:.1f} s not counted)", wall, n))
        for label, wall, n in rows:
            print(f"  {label:60s} {n} runs in {wall:6.2f} s = {60 * n / wall:7.1f} runs/min")
        bwall, bn = bare(spec, tmp)
        per_bare, per_sweep = bwall / bn, rows[0][1] / rows[0][2]
        print(f"  bare run_experiment, one after the other: {bn} runs in {bwall:.2f} s ({1e3 * per_bare:.1f} ms/run)")
        print(
            f"  per-run overhead of the 1-worker sweep: {1e3 * (per_sweep - per_bare):+.2f} ms/run "
            f"= {100 * (per_sweep / per_bare - 1):+.1f} % (target < 5 %)"
        )


if __name__ == "__main__":
    main()
