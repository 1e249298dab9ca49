"""Benchmark (not a test): jitter and missed deadlines of the 2 ms hardware loop.

Runs the whole hardware path -- rt_loop, CAN backend, DBC, virtual bus and the
in-process emulated robot -- for 18,750 cycles (37.5 s, the paper's experiment)
and prints the loop's timing statistics, plus what else the machine was doing
(load average, busiest other processes), since the numbers mean little without it.

    python benchmarks/bench_rt_jitter.py                       # emulated iiwa (PyBullet)
    python benchmarks/bench_rt_jitter.py CONFIG --cycles 5000 --json out.json

Target (DESIGN.md): period jitter p99 <= 200 us and no missed deadline on an
otherwise idle machine. Definitions: ``rt_loop.timing_stats`` and docs/can.md
section 5 (a missed deadline is a release passed over, or a tick whose commands
went out after the next release; each counted once). Run it as root (or with rtprio/memlock limits, see
docs/can.md) so that SCHED_FIFO and mlockall take effect.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def machine_state() -> dict[str, object]:
    load = os.getloadavg()
    try:
        ps = subprocess.run(
            ["ps", "-eo", "pcpu,comm", "--sort=-pcpu"], capture_output=True, text=True, timeout=10
        ).stdout.splitlines()[1:6]
    except (OSError, subprocess.SubprocessError):
        ps = []
    return {
        "loadavg_1_5_15": [round(x, 2) for x in load],
        "cpus": os.cpu_count(),
        "top_processes": [p.strip() for p in ps],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "can" / "emulated-iiwa.toml"))
    ap.add_argument("--cycles", type=int, default=18_750)
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()

    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.run import run_experiment as run_hardware

    exp, text = load_experiment(args.config)
    h = exp.run.sample_time_s
    exp = exp.model_copy(update={"run": exp.run.model_copy(update={"duration_s": args.cycles * h})})
    before = machine_state()
    with tempfile.TemporaryDirectory() as tmp:
        res = run_hardware(
            exp,
            text,
            log_path=Path(tmp) / "bench.mcap",
            progress=sys.stderr.isatty(),
            config_label=args.config,
        )
    after = machine_state()
    out = {
        "config": args.config,
        "cycles_planned": args.cycles,
        "status": res.status,
        "reason": res.reason,
        "samples": res.samples,
        "wall_s": round(res.wall_s, 3),
        "timing": {k: round(v, 1) for k, v in res.timing.items()},
        "mae_deg": {k: round(v, 4) for k, v in res.mae.items()},
        "machine_before": before,
        "machine_after": after,
    }
    t = res.timing
    print(f"{res.samples} cycles at {h * 1e3:g} ms, status {res.status} {res.reason}")
    print(
        f"period jitter  p50 {t.get('jitter_p50_us', float('nan')):8.1f} us   "
        f"p99 {t.get('jitter_p99_us', float('nan')):8.1f} us   "
        f"max {t.get('jitter_max_us', float('nan')):9.1f} us"
    )
    print(
        f"wake latency   p50 {t.get('latency_p50_us', float('nan')):8.1f} us   "
        f"p99 {t.get('latency_p99_us', float('nan')):8.1f} us   "
        f"max {t.get('latency_max_us', float('nan')):9.1f} us"
    )
    print(
        f"missed deadlines {t['missed_deadlines']:.0f} (late sends {t.get('late_sends', 0):.0f}, "
        f"skipped {t['skipped_periods']:.0f}, slipped {t.get('slipped_periods', 0):.0f} periods);  "
        f"SCHED_FIFO {bool(t['sched_fifo'])}, mlockall {bool(t['memory_locked'])}"
    )
    print(
        f"feedback age   p50 {t.get('feedback_age_p50_us', float('nan')):8.1f} us   "
        f"max {t.get('feedback_age_max_us', float('nan')):9.1f} us (watchdog: the stalest joint's frame)"
    )
    print("tracking MAE (deg): " + ", ".join(f"{k} {v:.3f}" for k, v in res.mae.items()))
    print(
        f"machine: load {before['loadavg_1_5_15']} before, {after['loadavg_1_5_15']} after; "
        f"busiest: {'; '.join(after['top_processes'][:3])}"
    )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0 if res.status == "completed" else 1


if __name__ == "__main__":
    sys.exit(main())
