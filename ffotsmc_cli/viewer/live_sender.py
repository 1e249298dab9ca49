"""The live view's sender: a child process that turns queued ticks into Rerun data.

Started by :class:`ffotsmc_cli.viewer.live.LiveView` as
``python -m ffotsmc_cli.viewer.live_sender``. Its stdin is the view's queue:

1. one JSON line: the run (name, variant, joints, h, URDF metadata), the sinks
   (gRPC URLs, an .rrd path), the row layout;
2. ``ref_rows`` rows of 3 float64: the desired end-effector path (decimated);
3. then one fixed-size row of float64 per kept tick (:func:`row_fields`).

It answers ``ready`` on stdout once its sinks are open (the run starts then).

Every :data:`BATCH_S` it takes what has arrived and sends it to its outputs:
Rerun (gRPC and/or an .rrd file) as columns under the replay's entities and
blueprint (``rerun_layout.py``), and, with ``--foxglove``, a Foxglove WebSocket
server on 127.0.0.1 (``foxglove_live.py``). End of stdin ends the
view: the last batch, a bounded flush, and one JSON line of statistics on stdout.
A sink that fails (a viewer closed mid-run) is counted, never raised: the run
does not depend on this process at all.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: How often the sender sends what has arrived (s).
BATCH_S = 0.05


def row_fields(n: int) -> list[tuple[str, int]]:
    """(field, width) of one queued row, in order."""
    per_joint = [(f, n) for f in ("x", "x_d", "e", "s", "psi_hat", "tau")]
    return [
        ("k", 1),
        ("period_s", 1),
        ("compute_s", 1),
        ("feedback_age_s", 1),
        *per_joint,
        ("ee", 3),
        ("ee_d", 3),
    ]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")


def _read_exact(fd: int, size: int) -> bytes:
    out = bytearray()
    while len(out) < size:
        part = os.read(fd, size - len(out))
        if not part:
            break
        out += part
    return bytes(out)


def _read_line(fd: int) -> bytes:
    out = bytearray()
    while not out.endswith(b"\n"):
        part = os.read(fd, 1)
        if not part:
            break
        out += part
    return bytes(out)


def _cols(rows: np.ndarray, slices: dict[str, slice], h: float) -> tuple[np.ndarray, np.ndarray, dict]:
    k = rows[:, 0].astype(np.int64)
    cols = {name: rows[:, s] for name, s in slices.items()}
    for name in ("period_s", "compute_s", "feedback_age_s"):
        cols[name] = cols[name][:, 0]
    return k * h, k, cols


class RerunOutput:
    """The Rerun sinks: gRPC viewers or servers and/or an .rrd file."""

    def __init__(self, cfg: dict[str, Any], ref_ee: np.ndarray | None, notes: list[str]) -> None:
        import rerun as rr

        from ffotsmc_cli.viewer import rerun_layout as L

        self.L = L
        meta = cfg.get("metadata", {})
        tree = L.load_tree_from_metadata(meta, notes)
        self.layout = L.Layout(
            joint_names=list(cfg["joint_names"]),
            revolute=list(cfg["revolute"]),
            has_ee=bool(cfg["has_ee"]),
            feedback_age=bool(cfg["wall_clock"]),
            robot_root=f"/robot/{tree.name}" if tree is not None else None,
            root_frame=tree.root_link().name if tree is not None else None,
            signals=frozenset(cfg.get("signals", L.JOINT_FIELDS)),
        )
        rec = rr.RecordingStream("ffotsmc")
        sinks: list[Any] = [rr.GrpcSink(url) for url in cfg["connect"]]
        if cfg.get("save"):
            Path(cfg["save"]).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(cfg["save"]))
        rec.set_sinks(*sinks, default_blueprint=L.blueprint(self.layout))
        rec.send_recording_name(f"{cfg['name']} {cfg['variant']} (live)")
        L.log_styles(rec, self.layout)
        self.pairs: list[tuple[int, Any]] = []
        if tree is not None:
            tree.log_urdf_to_recording(rec)
            self.pairs = L.joint_map(tree, meta.get("urdf_joint_names", ""), self.layout.joint_names, notes)
        if self.layout.has_ee:
            L.log_end_effector_static(rec, self.layout.root_frame, {"ee_d": ref_ee})
        info = f"{cfg['name']}, {cfg['variant']}: live at {cfg['rate_hz']:g} Hz (every {cfg['every']} ticks)"
        rec.log("/run/info", rr.TextDocument(info, media_type="text/plain"), static=True)
        self.rec = rec

    def send(self, t: np.ndarray, k: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        L, rec = self.L, self.rec
        L.send_signals(rec, self.layout, t, k, cols)
        if self.pairs:
            L.send_robot(rec, self.pairs, t, k, cols["x"])
        if self.layout.has_ee:
            L.send_end_effector(rec, t, k, cols)

    def close(self, timeout_s: float) -> None:
        try:
            self.rec.flush(timeout_sec=timeout_s)
        finally:
            with contextlib.suppress(Exception):
                self.rec.disconnect()


class Sender:
    """Rows in, the outputs the view asked for (module docstring)."""

    def __init__(self, cfg: dict[str, Any], ref_ee: np.ndarray | None) -> None:
        self.h = float(cfg["h"])
        self.stats: dict[str, Any] = {"frames_sent": 0, "send_errors": 0, "error": "", "notes": []}
        self.slices: dict[str, slice] = {}
        at = 0
        for name, width in row_fields(int(cfg["n_joints"])):
            self.slices[name] = slice(at, at + width)
            at += width
        self.width = at
        self.outputs: list[Any] = []
        if cfg["connect"] or cfg.get("save"):
            self.outputs.append(RerunOutput(cfg, ref_ee, self.stats["notes"]))
        if cfg.get("foxglove_port"):
            from ffotsmc_cli.viewer.foxglove_live import FoxgloveOutput

            self.outputs.append(FoxgloveOutput(cfg, ref_ee))

    def send(self, rows: np.ndarray) -> None:
        if not len(rows):
            return
        t, k, cols = _cols(rows, self.slices, self.h)
        ok = False
        for out in self.outputs:
            try:
                out.send(t, k, cols)
                ok = True
            except Exception as exc:  # noqa: BLE001 - a sink's failure is counted, never fatal
                self._error(exc)
        if ok:
            self.stats["frames_sent"] += len(rows)

    def _error(self, exc: BaseException) -> None:
        self.stats["send_errors"] += 1
        if not self.stats["error"]:
            self.stats["error"] = _first_line(exc)

    def close(self, timeout_s: float) -> None:
        for out in self.outputs:
            try:
                out.close(timeout_s)
            except Exception as exc:  # noqa: BLE001 - a viewer that went away
                self._error(exc)


def main() -> int:
    # Whatever the parent runs at, the sender runs at normal priority.
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    # Ctrl-C reaches the whole process group: the run ends on it and then closes the
    # pipe, and the sender sends what it still has; it must not die first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # stdout is the answer channel (``ready``, the statistics); whatever a library
    # prints there goes to stderr instead.
    answer = os.fdopen(os.dup(sys.stdout.fileno()), "w")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    fd = sys.stdin.fileno()
    cfg = json.loads(_read_line(fd) or b"null")
    if not isinstance(cfg, dict):
        return 2
    n_ref = int(cfg.get("ref_rows", 0))
    ref = None
    if n_ref:
        ref = np.frombuffer(_read_exact(fd, 24 * n_ref), dtype="<f8").reshape(-1, 3)
    sender = Sender(cfg, ref)
    answer.write("ready\n")  # the view waits for this before the run starts
    answer.flush()
    row_bytes = 8 * sender.width
    os.set_blocking(fd, False)
    pending = bytearray()
    done = False
    while not done:
        time.sleep(BATCH_S)
        while True:
            try:
                part = os.read(fd, 1 << 20)
            except BlockingIOError:
                break
            if not part:
                done = True
                break
            pending += part
        whole = len(pending) // row_bytes * row_bytes
        if whole:
            rows = np.frombuffer(bytes(pending[:whole]), dtype="<f8").reshape(-1, sender.width)
            del pending[:whole]
            sender.send(rows)
    sender.close(float(cfg.get("close_timeout_s", 5.0)))
    stats = sender.stats
    if not stats["error"]:
        del stats["error"]
    answer.write(json.dumps(stats) + "\n")
    answer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
