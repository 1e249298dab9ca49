"""Benchmark (not a test): jitter and missed deadlines of the 2 ms hardware loop, measured fairly.

Fair means against what the machine itself allows, in the same run:

1. a **bare loop** first: the real-time loop's own schedule (absolute deadlines,
   ``time.sleep`` to ``spin_s`` before each release, then a spin), under the same
   ``realtime()`` setup (SCHED_FIFO, mlockall, no GC where permitted), doing
   nothing else, for as many cycles;
2. then the **whole hardware path**: ``run/realtime.py``, the CAN arm, the DBC,
   the log with ``/can/frames``, against the emulated drives running in a
   **separate process** (as real drives are: they do not share this
   interpreter), connected over a point-to-point link on 127.0.0.1.

It reports both loops' period jitter (``analysis.timing.period_jitter``: each
wake-up-to-wake-up period against its nominal length) and the loop's p99 as a
ratio to the bare loop's (target <= 1.5), and the missed deadlines of both (a
release passed over by more than a period; for the control loop also a tick
whose commands went out after the next release), plus the machine's load.

    python benchmarks/bench_rt_jitter.py                       # emulated iiwa (PyBullet), 18,750 cycles
    python benchmarks/bench_rt_jitter.py --cycles 5000 --json out.json
    python benchmarks/bench_rt_jitter.py --no-frames           # without /can/frames, for its cost

The link: python-can's ``virtual`` bus reaches only its own process, and this
machine may have no ``vcan`` (SocketCAN) module, so the two processes exchange
frames as UDP datagrams on 127.0.0.1 through :class:`LoopbackUdpBus`, a minimal
``can.BusABC`` (one datagram per frame, ``select`` for the receive timeout),
hand-written here because python-can's ``udp_multicast`` sends to a multicast
group, which leaves the host. On a machine with vcan, ``--socketcan vcan0`` uses
SocketCAN instead. Run as root (or with the rtprio/memlock limits of
docs/can.md) so that SCHED_FIFO and mlockall take effect.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_FRAME = struct.Struct("<dIBB8s")  # timestamp, id, flags (1 ext, 2 error, 4 remote), dlc, data


class LoopbackUdpBus(can.BusABC):
    """A point-to-point CAN link between two processes: UDP datagrams on 127.0.0.1."""

    def __init__(self, port: int, peer_port: int, **kwargs: Any) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.bind(("127.0.0.1", port))
        self._sock.setblocking(False)
        self._peer = ("127.0.0.1", peer_port)
        self.channel_info = f"udp 127.0.0.1:{port} <-> {peer_port}"
        super().__init__(channel=port, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = (
            (1 if msg.is_extended_id else 0)
            | (2 if msg.is_error_frame else 0)
            | (4 if msg.is_remote_frame else 0)
        )
        data = bytes(msg.data).ljust(8, b"\x00")[:8]
        try:
            self._sock.sendto(_FRAME.pack(time.time(), msg.arbitration_id, flags, msg.dlc, data), self._peer)
        except OSError as exc:
            raise can.CanOperationError(str(exc)) from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            raw = self._sock.recv(64)
        except BlockingIOError:
            if timeout == 0:
                return None, False
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return None, False
            raw = self._sock.recv(64)
        _, can_id, flags, dlc, data = _FRAME.unpack(raw)
        msg = can.Message(
            timestamp=time.time(),
            arbitration_id=can_id,
            is_extended_id=bool(flags & 1),
            is_error_frame=bool(flags & 2),
            is_remote_frame=bool(flags & 4),
            dlc=dlc,
            data=data[:dlc],
        )
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


def _free_ports() -> tuple[int, int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = tuple(s.getsockname()[1] for s in socks)
    for s in socks:
        s.close()
    return ports  # type: ignore[return-value]


def _open_link(link: tuple[str, Any]) -> can.BusABC:
    kind, arg = link
    if kind == "socketcan":
        return can.Bus(interface="socketcan", channel=arg)
    return LoopbackUdpBus(*arg)


def _drives(config: str, cycles: int, link: tuple[str, Any], ready: Any, stop: Any) -> None:
    """The emulated drives, in their own process (the child of the benchmark)."""
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.plants.can.emulator import Emulator
    from ffotsmc_cli.run.realtime import realtime

    exp, _ = load_experiment(config)
    bus = _open_link(link)
    em = Emulator.from_config(exp.plant, exp.run.sample_time_s, bus=bus)
    ready.set()
    # Real drives answer a SYNC within microseconds: the emulated ones get the
    # loop's own real-time setup (SCHED_FIFO at plant.realtime.priority where
    # permitted), so that on a loaded host they are not the ones that are late.
    try:
        with realtime(exp.plant.realtime, warn=False):
            em.run(should_stop=stop.is_set)
    finally:
        em.close()
        bus.shutdown()


def bare_loop(cycles: int, h: float, spin_s: float) -> tuple[np.ndarray, int]:
    """The loop's schedule with nothing in it: (periods, missed releases)."""
    perf, sleep = time.perf_counter, time.sleep
    periods = np.zeros(cycles)
    t0 = perf() + 10 * h
    prev = t0 - h
    missed = 0
    for i in range(cycles):
        deadline = t0 + i * h
        rest = deadline - perf() - spin_s
        if rest > 0:
            sleep(rest)
        while perf() < deadline:
            pass
        wake = perf()
        late = wake - deadline
        if late >= h:  # as the control loop's "slip": the grid moves, each release passed is missed
            skip = int(late / h)
            missed += skip
            t0 += skip * h
        periods[i] = wake - prev
        prev = wake
    return periods, missed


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
    ap.add_argument("--no-frames", action="store_true", help="plant.log_frames = false")
    ap.add_argument("--socketcan", default=None, help="a vcan/can channel instead of the UDP link")
    args = ap.parse_args()

    from ffotsmc_cli.analysis.timing import period_jitter
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.run.realtime import realtime, run_realtime
    from ffotsmc_cli.run.setup import prepare

    exp, text = load_experiment(args.config)
    h = exp.run.sample_time_s
    plant = exp.plant
    em_cfg = plant.emulate.model_copy(update={"in_process": False})
    plant = plant.model_copy(update={"emulate": em_cfg, "log_frames": not args.no_frames})
    exp = exp.model_copy(
        update={"plant": plant, "run": exp.run.model_copy(update={"duration_s": args.cycles * h})}
    )
    before = machine_state()

    # 1. The bare loop, under the same real-time setup.
    with realtime(plant.realtime, warn=True):
        bare_periods, bare_missed = bare_loop(args.cycles, h, plant.realtime.spin_s)
    bare_j = period_jitter(bare_periods, np.arange(args.cycles), h)

    # 2. The hardware path against drives in another process.
    if args.socketcan:
        link_loop, link_drives = ("socketcan", args.socketcan), ("socketcan", args.socketcan)
    else:
        a, b = _free_ports()
        link_loop, link_drives = ("udp", (a, b)), ("udp", (b, a))
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    child = ctx.Process(
        target=_drives, args=(args.config, args.cycles, link_drives, ready, stop), daemon=True
    )
    child.start()
    try:
        if not ready.wait(60):
            raise SystemExit("the emulated drives did not start")
        with tempfile.TemporaryDirectory() as tmp:
            session = prepare(exp, text, log_path=Path(tmp) / "bench.mcap", config_label=args.config)
            session.plant.bus.shutdown()  # the virtual bus prepare() opened: use the link
            session.plant.bus = _open_link(link_loop)
            res = run_realtime(session, progress=sys.stderr.isatty())
    finally:
        stop.set()
        child.join(10)
        if child.is_alive():
            child.terminate()
    after = machine_state()
    t = res.timing
    bare_p99 = float(np.percentile(bare_j, 99)) * 1e6
    ratio = t.get("jitter_p99_us", math.nan) / bare_p99 if bare_p99 > 0 else math.inf
    out = {
        "config": args.config,
        "link": "socketcan " + args.socketcan if args.socketcan else "udp 127.0.0.1 (separate process)",
        "frames_logged": not args.no_frames,
        "cycles_planned": args.cycles,
        "status": res.status,
        "reason": res.reason,
        "samples": res.samples,
        "bare": {
            "jitter_p50_us": round(float(np.percentile(bare_j, 50)) * 1e6, 1),
            "jitter_p99_us": round(bare_p99, 1),
            "jitter_max_us": round(float(bare_j.max()) * 1e6, 1),
            "missed_deadlines": bare_missed,
        },
        "jitter_p99_ratio": round(ratio, 2),
        "timing": {k: round(v, 1) for k, v in t.items()},
        "mae_deg": {k: round(v, 4) for k, v in res.mae.items()},
        "machine_before": before,
        "machine_after": after,
    }
    b = out["bare"]
    print(f"{res.samples} cycles at {h * 1e3:g} ms, status {res.status} {res.reason}")
    print(f"drives: {out['link']}; /can/frames {'on' if out['frames_logged'] else 'off'}")
    print(
        f"bare loop      p50 {b['jitter_p50_us']:8.1f} us   p99 {b['jitter_p99_us']:8.1f} us   "
        f"max {b['jitter_max_us']:9.1f} us   missed deadlines {bare_missed}"
    )
    print(
        f"control loop   p50 {t.get('jitter_p50_us', math.nan):8.1f} us   "
        f"p99 {t.get('jitter_p99_us', math.nan):8.1f} us   max {t.get('jitter_max_us', math.nan):9.1f} us   "
        f"missed deadlines {t['missed_deadlines']:.0f} (late sends {t.get('late_sends', 0):.0f}, "
        f"skipped {t['skipped_periods']:.0f}, slipped {t.get('slipped_periods', 0):.0f})"
    )
    print(f"p99 jitter ratio (control / bare): {ratio:.2f} (target <= 1.5)")
    print(
        f"cycle p99 {t.get('cycle_p99_us', math.nan):.1f} us, "
        f"compute p99 {t.get('compute_p99_us', math.nan):.1f} us; "
        f"SCHED_FIFO {bool(t['sched_fifo'])}, mlockall {bool(t['memory_locked'])}"
    )
    print("tracking MAE (deg): " + ", ".join(f"{k} {v:.4f}" for k, v in res.mae.items()))
    print(
        f"machine: load {before['loadavg_1_5_15']} before, {after['loadavg_1_5_15']} after; "
        f"busiest: {'; '.join(after['top_processes'][:3])}"
    )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0 if res.status == "completed" else 1


if __name__ == "__main__":
    sys.exit(main())
