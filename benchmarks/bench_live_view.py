"""Benchmark (not a test): what the live Rerun view costs the control loops.

    python benchmarks/bench_live_view.py [--lockstep-s 5] [--cycles 5000] [--repeat 3] [--json out.json]

1. Lock-step loop (the simulated iiwa, configs/sim-iiwa/assembly.toml, shortened):
   wall time per tick of the loop (the view's close at the end excluded) without
   the view, with the view saving an .rrd file, and with the view streaming
   to a Rerun gRPC server on 127.0.0.1 (``rerun --serve-grpc``, started here,
   standing in for a viewer); best of ``--repeat`` interleaved runs. Also the
   hook's own cost in the loop's thread (the modulo, the row and its write into
   the sender's pipe), timed in isolation.
2. Real-time loop (the emulated CAN iiwa, configs/can/emulated-iiwa.toml, the
   whole hardware path on the virtual bus): ``--cycles`` cycles without the view
   and with it streaming to the gRPC server, alternating, ``--repeat`` times
   each, in this one process, and their period jitter, wake-up latency and
   missed deadlines side by side. Both runs
   are given the iiwa's URDF (the emulated arm's own), so both write the
   Foxglove /tf topics and the view shows the 3D arm: the only difference is
   the view.

Prints the machine's load before and after: on a shared machine the numbers
are the machine's as much as the code's.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def machine_load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GrpcServer:
    """``rerun --serve-grpc`` on 127.0.0.1, saving what it receives (a stand-in for a viewer)."""

    def __init__(self, rrd: Path) -> None:
        from ffotsmc_cli.viewer.replay import rerun_executable

        self.port = free_port()
        cmd = [rerun_executable(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(self.port)]
        self.proc = subprocess.Popen(
            [*cmd, "--save", str(rrd)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, "CI": "1"},
        )
        for _ in range(300):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.1)
        self.stop()
        raise RuntimeError("rerun --serve-grpc did not start")

    @property
    def url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.port}/proxy"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


def lockstep(seconds: float, repeat: int, server: GrpcServer, tmp: Path) -> dict[str, object]:
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.run.lockstep import run_lockstep
    from ffotsmc_cli.run.setup import prepare
    from ffotsmc_cli.viewer.live import LiveViewSpec

    exp, text = load_experiment(ROOT / "configs" / "sim-iiwa" / "assembly.toml")
    exp = exp.model_copy(update={"run": exp.run.model_copy(update={"duration_s": seconds})})
    modes = {
        "no view": None,
        "view -> .rrd file": LiveViewSpec(save=tmp / "live.rrd"),
        "view -> gRPC server": LiveViewSpec(connect=(server.url,)),
    }
    best: dict[str, float] = {}
    stats: dict[str, dict] = {}
    for rep in range(repeat):
        for name, spec in modes.items():  # interleaved: all see the same machine state
            log = tmp / f"ls-{rep}-{len(best)}-{time.monotonic_ns()}.mcap"
            session = prepare(exp, text, log_path=log, view=spec)
            closing = [0.0]
            if session.view is not None:
                # The loop's time without the view's close at the end (its last batch, the flush).
                close = session.view.close

                def timed_close(close=close) -> dict:  # noqa: ANN001
                    t0 = time.perf_counter()
                    out = close()
                    closing[0] = time.perf_counter() - t0
                    return out

                session.view.close = timed_close
            res = run_lockstep(session, progress=False)
            per_tick = (res.wall_s - closing[0]) / max(1, res.samples) * 1e6
            if name not in best or per_tick < best[name]:
                best[name] = per_tick
                if spec is not None:
                    from ffotsmc_cli.logs import read_log

                    stats[name] = json.loads(read_log(log).end["live_view"])
            log.unlink()
    return {"us_per_tick": best, "view_end_records": stats, "samples": round(seconds / exp.run.sample_time_s)}


def hook_cost(tmp: Path, calls: int = 200_000) -> dict[str, float]:
    """The loop thread's side of the view alone: calls of LiveView for 7 joints, every 10th kept
    (a kept tick is one row written into the sender's pipe; a full pipe drops, also counted)."""
    from ffotsmc_cli.control.controller import Diagnostics
    from ffotsmc_cli.viewer.live import LiveView, LiveViewSpec

    n, h = 7, 0.002
    ref = np.zeros((calls, n))
    view = LiveView(
        LiveViewSpec(save=tmp / "hook.rrd"),
        name="bench",
        variant="FFOTSMCSPO",
        joint_names=[f"j{j}" for j in range(n)],
        revolute=[True] * n,
        h=h,
        wall_clock=False,
        metadata={},
        ref_x=ref,
        ref_ee=None,
    ).start()
    z = np.zeros(n)
    d = Diagnostics(z, z, z, z, z, z, z, z)
    clock = time.perf_counter_ns
    dt = np.empty(calls)
    for k in range(calls):
        t0 = clock()
        view(k, z, d, z, None, h, 1e-5, 0.0)
        dt[k] = clock() - t0
    rec = view.close()
    kept = dt[:: view.every] / 1e3
    skipped = np.delete(dt, np.s_[:: view.every]) / 1e3
    return {
        "mean_us_per_tick": round(float(dt.mean() / 1e3), 3),
        "kept_tick_median_us": round(float(np.median(kept)), 2),
        "kept_tick_p99_us": round(float(np.percentile(kept, 99)), 2),
        "skipped_tick_median_us": round(float(np.median(skipped)), 3),
        "frames_sent": rec["frames_sent"],
        "frames_dropped": rec["frames_dropped"],
    }


def realtime(cycles: int, repeat: int, server: GrpcServer, tmp: Path) -> dict[str, dict]:
    import pybullet_data

    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.logs import read_log
    from ffotsmc_cli.run.realtime import run_realtime
    from ffotsmc_cli.run.setup import prepare
    from ffotsmc_cli.viewer.live import LiveViewSpec

    path = ROOT / "configs" / "can" / "emulated-iiwa.toml"
    exp, text = load_experiment(path)
    exp = exp.model_copy(
        update={"run": exp.run.model_copy(update={"duration_s": cycles * exp.run.sample_time_s})}
    )
    urdf = {
        "urdf": str(Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"),
        "urdf_joint_names": json.dumps([j.name for j in exp.plant.joints]),
    }
    out: dict[str, dict] = {}
    modes = (("without view", None), ("with view", LiveViewSpec(connect=(server.url,))))
    for rep, (mode, spec) in [(r, m) for r in range(repeat) for m in modes]:
        name = f"{mode} #{rep + 1}"
        load = machine_load()
        log = tmp / f"rt-{name.replace(' ', '-').replace('#', '')}.mcap"
        session = prepare(exp, text, log_path=log, extra_metadata=urdf, view=spec)
        res = run_realtime(session, progress=False)
        end = read_log(log).end or {}
        t = res.timing
        out[name] = {
            "status": res.status,
            "samples": res.samples,
            "jitter_p50_us": round(t.get("jitter_p50_us", float("nan")), 1),
            "jitter_p99_us": round(t.get("jitter_p99_us", float("nan")), 1),
            "jitter_max_us": round(t.get("jitter_max_us", float("nan")), 1),
            "latency_p99_us": round(t.get("latency_p99_us", float("nan")), 1),
            "cycle_p99_us": round(t.get("cycle_p99_us", float("nan")), 1),
            "missed_deadlines": t.get("missed_deadlines"),
            "sched_fifo": bool(t.get("sched_fifo")),
            "load_before": load,
            "load_after": machine_load(),
            "live_view": json.loads(end["live_view"]) if "live_view" in end else None,
        }
        log.unlink()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lockstep-s", type=float, default=5.0, help="robot time of each lock-step run (s)")
    ap.add_argument("--cycles", type=int, default=5000, help="cycles of each real-time run")
    ap.add_argument("--repeat", type=int, default=3, help="lock-step: best of; real-time: runs of each")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    result: dict[str, object] = {"load_start": machine_load(), "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        server = GrpcServer(tmp / "server.rrd")
        try:
            hook = hook_cost(tmp)
            result["hook"] = hook
            print(
                "hook in the loop's thread, 7 joints, every 10th tick kept: "
                f"mean {hook['mean_us_per_tick']} us per tick "
                f"(kept tick median {hook['kept_tick_median_us']} us, "
                f"p99 {hook['kept_tick_p99_us']} us; skipped tick {hook['skipped_tick_median_us']} us)"
            )
            ls = lockstep(args.lockstep_s, args.repeat, server, tmp)
            result["lockstep"] = ls
            base = ls["us_per_tick"]["no view"]  # type: ignore[index]
            print(
                f"lock-step loop, sim-iiwa, {ls['samples']} ticks, best of {args.repeat}; wall us per tick:"
            )
            for name, us in ls["us_per_tick"].items():  # type: ignore[union-attr]
                print(f"  {name:<22}{us:8.1f}  ({us - base:+.1f})")
            rt = realtime(args.cycles, args.repeat, server, tmp)
            result["realtime"] = rt
            print(f"real-time loop, emulated CAN iiwa, {args.cycles} cycles per run, one process:")
            print(
                f"  {'':<14}{'jitter p50':>11}{'p99':>9}{'max':>10}{'missed':>8}  frames sent/dropped  load"
            )
            for name, r in rt.items():
                lv = r["live_view"]
                fr = f"{lv['frames_sent']}/{lv['frames_dropped']}" if lv else "-"
                print(
                    f"  {name:<16}{r['jitter_p50_us']:11.1f}{r['jitter_p99_us']:9.1f}"
                    f"{r['jitter_max_us']:10.1f}"
                    f"{r['missed_deadlines']:8.0f}  {fr:>19}  {r['load_before']} -> {r['load_after']}"
                    f"  ({r['status']}, SCHED_FIFO {r['sched_fifo']})"
                )
        finally:
            server.stop()
    result["load_end"] = machine_load()
    print(
        f"machine: {os.cpu_count()} cpus, load {result['load_start']} at start, {result['load_end']} at end"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
