"""Benchmark: the log writer's cost per tick, ours against mcap's own ``Writer``.

    python benchmarks/bench_log.py [--ticks 20000] [--repeat 5]

Both write the same file content for the 7-joint arm with an end effector (both
topics, /ffotsmc/tick and /joint_states, per tick), 256 KiB chunks, LZ4, to an
unbuffered stream (every write an ``os.write``: the crash guarantee). For
``mcap.writer.Writer`` the two CDR payloads of a tick are built with the same
encoders (``struct`` + :class:`JointStateEncoder`), so the difference is the
writer itself. Prints microseconds per tick (mean over all ticks, chunk
compression included; median; p99; the worst tick, a chunk flush), the best of
``--repeat`` runs, and what a SIGKILL at a few points loses with each writer (the
crash guarantee: at most one chunk). A third row is our writer with the
Foxglove topics of the iiwa (``viewer/foxglove_topics.py``) on top. The project's rule (``logs/writer.py``):
switch to mcap's Writer if it keeps the guarantee and costs at most 2 us per tick
more. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import gc
import io
import os
import signal
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ffotsmc_cli.logs import (  # noqa: E402
    CDR_LE_HEADER,
    JOINT_SIGNALS,
    JOINT_STATE_MSGDEF,
    JOINT_STATE_SCHEMA,
    JOINT_STATE_TOPIC,
    META_RUN,
    TICK_SCHEMA,
    TICK_TOPIC,
    JointStateEncoder,
    LogWriter,
    tick_schema,
)
from ffotsmc_cli.logs.writer import _UnbufferedFile  # noqa: E402

N = 7
H = 0.002
CHUNK = 256 * 1024
NAMES = [f"iiwa_joint_{j + 1}" for j in range(N)]
META = {"name": "bench", "n_joints": str(N), "with_ee": "true", "joint_names": str(NAMES)}


def signals(ticks: int) -> tuple[list, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per tick: the 13 joint-signal arrays, ee, ee_d, timing, and the same values as
    the one row the 2 ms loop hands our writer (``LogWriter.write_row``: the loop and
    the controller write the signals into it in place, so building it is not the
    writer's cost)."""
    rng = np.random.default_rng(0)
    joints = [tuple(rng.standard_normal((len(JOINT_SIGNALS), N))) for _ in range(ticks)]
    ee, ee_d = rng.standard_normal((ticks, 3)), rng.standard_normal((ticks, 3))
    timing = rng.random((ticks, 3))
    rows = np.hstack([np.array(joints).reshape(ticks, -1), ee, ee_d])
    return joints, ee, ee_d, timing, rows


class OursTick:
    """The project's writer, as the loops call it."""

    def __init__(self, path: Path) -> None:
        self.w = LogWriter(
            path, n_joints=N, with_ee=True, metadata=META, config_text="", start_time_ns=0, chunk_size=CHUNK
        )

    def tick(self, k, joints, ee, ee_d, timing, row) -> None:  # noqa: ANN001
        self.w.write_row(k, k * H, row, timing[0], timing[1], timing[2], False)

    def close(self) -> None:
        self.w.finish("completed")


class OursFoxgloveTick(OursTick):
    """The project's writer plus the Foxglove topics of an arm with a URDF (the iiwa):
    /robot_description and /tf_static once, /tf and both end-effector points at 50 Hz."""

    def __init__(self, path: Path) -> None:
        import pybullet_data

        from ffotsmc_cli.viewer.foxglove_topics import TF_RATE_HZ, FoxgloveTopics
        from ffotsmc_cli.viewer.urdf_kinematics import ArmKinematics, UrdfModel

        super().__init__(path)
        model = UrdfModel.from_file(Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf")
        kin = ArmKinematics(model, [j.name for j in model.movable()])
        self.topics = FoxgloveTopics(self.w, kin, round(1 / (TF_RATE_HZ * H)))

    def tick(self, k, joints, ee, ee_d, timing, row) -> None:  # noqa: ANN001
        self.w.write_row(k, k * H, row, timing[0], timing[1], timing[2], False)
        self.topics.tick(k, joints[0], joints[2], ee, ee_d)


class McapTick:
    """mcap.writer.Writer over the same unbuffered stream, same chunk size, LZ4."""

    def __init__(self, path: Path) -> None:
        from mcap.writer import CompressionType, Writer

        self.out = _UnbufferedFile(path)  # not a RawIOBase: the Writer does not buffer it
        self.w = Writer(self.out, chunk_size=CHUNK, compression=CompressionType.LZ4)
        self.w.start(profile="ros2", library="bench")
        self.w.add_metadata(META_RUN, META)
        sid = self.w.register_schema(TICK_SCHEMA, "ros2msg", tick_schema(N, True).encode())
        self.cid = self.w.register_channel(TICK_TOPIC, "cdr", sid)
        jsid = self.w.register_schema(JOINT_STATE_SCHEMA, "ros2msg", JOINT_STATE_MSGDEF.encode())
        self.jcid = self.w.register_channel(JOINT_STATE_TOPIC, "cdr", jsid)
        self.js = JointStateEncoder(NAMES)
        self.head = struct.Struct("<4sQd")
        self.tail = struct.Struct("<dddB")

    def tick(self, k, joints, ee, ee_d, timing, row) -> None:  # noqa: ANN001, ARG002 - row: ours only
        jb = b"".join([a.tobytes() for a in joints])
        ts = round(k * H * 1e9)
        payload = b"".join(
            (
                self.head.pack(CDR_LE_HEADER, k, k * H),
                jb,
                ee.tobytes(),
                ee_d.tobytes(),
                self.tail.pack(timing[0], timing[1], timing[2], 0),
            )
        )
        self.w.add_message(self.cid, ts, payload, ts, k & 0xFFFFFFFF)
        n8 = 8 * N
        js = self.js.encode(ts, jb[:n8], jb[n8 : 2 * n8], jb[8 * n8 : 9 * n8])
        self.w.add_message(self.jcid, ts, js, ts, k & 0xFFFFFFFF)

    def close(self) -> None:
        self.w.finish()
        self.out.close()


WRITERS = {
    "ffotsmc LogWriter": OursTick,
    "mcap.writer.Writer": McapTick,
    "LogWriter + Foxglove": OursFoxgloveTick,
}


def run_once(cls, d: Path, data, tag: str) -> np.ndarray:  # noqa: ANN001
    joints, ee, ee_d, timing, rows = data
    path = d / f"{tag}.mcap"
    w = cls(path)
    dt = np.empty(len(joints))
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for k in range(len(joints)):
            t0 = clock()
            w.tick(k, joints[k], ee[k], ee_d[k], timing[k], rows[k])
            dt[k] = clock() - t0
    finally:
        gc.enable()
    w.close()
    path.unlink()
    return dt / 1e3


def killed_loss(cls, d: Path, data, at: int) -> tuple[int, int]:  # noqa: ANN001
    """Write ``at`` ticks in a child, SIGKILL it, count the ticks a reader finds."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    joints, ee, ee_d, timing, rows = data
    path = d / f"killed-{cls.__name__}-{at}.mcap"
    pid = os.fork()
    if pid == 0:  # the child: write, then die without any cleanup
        try:
            w = cls(path)
            for k in range(at):
                w.tick(k, joints[k], ee[k], ee_d[k], timing[k], rows[k])
        finally:
            os.kill(os.getpid(), signal.SIGKILL)
    os.waitpid(pid, 0)
    found = 0
    try:
        for rec in StreamReader(io.BytesIO(path.read_bytes())).records:
            found += isinstance(rec, Message) and rec.channel_id == 1
    except Exception:  # noqa: BLE001, S110 - the file is cut: stop where the reader stops
        pass
    path.unlink()
    return at, found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    data = signals(args.ticks)
    per_chunk = None
    results: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for rep in range(args.repeat):
            for name, cls in WRITERS.items():  # interleaved: both see the same machine state
                dt = run_once(cls, d, data, f"{rep}")
                if name not in results or dt.mean() < results[name].mean():
                    results[name] = dt
        print(f"log writer, {N} joints with end effector, both topics, {CHUNK // 1024} KiB LZ4 chunks,")
        print(f"unbuffered os.write; {args.ticks} ticks, best of {args.repeat} runs; us per tick:")
        print(f"  {'writer':<20}{'mean':>8}{'median':>8}{'p99':>8}{'max':>9}")
        for name, dt in results.items():
            print(
                f"  {name:<20}{dt.mean():8.2f}{np.median(dt):8.2f}{np.percentile(dt, 99):8.2f}{dt.max():9.1f}"
            )
        ours, theirs, fox = (results[n].mean() for n in WRITERS)
        print(f"  difference (mcap - ours): {theirs - ours:+.2f} us per tick (rule: switch if <= +2.00)")
        print(
            f"  the Foxglove topics (/tf and the end-effector points at 50 Hz) add "
            f"{fox - ours:+.2f} us per tick"
        )
        # One chunk of the 7-joint arm with an end effector, in ticks (both topics).
        probe = d / "probe.mcap"
        w = OursTick(probe)
        while w.w._mcap.chunk_count == 0:
            k = w.w.samples
            w.tick(k, data[0][k], data[1][k], data[2][k], data[3][k], data[4][k])
        per_chunk = w.w.samples
        w.close()
        print(f"crash guarantee (SIGKILL after n ticks; one chunk = {per_chunk} ticks):")
        for name, cls in WRITERS.items():
            losses = [killed_loss(cls, d, data, at) for at in (50, per_chunk + 10, 3 * per_chunk + 1, 5000)]
            worst = max(at - found for at, found in losses)
            shown = ", ".join(f"{at - found} of {at}" for at, found in losses)
            verdict = "kept" if worst <= per_chunk else "NOT kept"
            print(f"  {name:<20} ticks lost: {shown}  -> at most one chunk: {verdict}")


if __name__ == "__main__":
    main()
