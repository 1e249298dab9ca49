"""Watch a run while it runs: the live Rerun view of ``run`` and ``compare``.

The loop calls the view once per tick (``Session.log``); the view keeps every
``every``-th tick (``rate_hz``, default 50 Hz: the 3D arm and the plots move
smoothly, and a 2 ms loop pays for one tick in ten) and hands it on as one
copied row to a bounded queue. A sender thread drains the queue every
:data:`BATCH_S` and sends the batch as columns (one ``send_columns`` per
entity, the replay's entities and blueprint, ``rerun_layout.py``) to the
sinks: a viewer or server over gRPC, and/or an .rrd file.

What the loop's thread does is a modulo, one ``numpy.concatenate`` and a
``deque.append``: it never waits for the sender, the network or a viewer. A
full queue (the sender fell behind, or is stuck on a viewer that stopped
reading) drops the tick and counts it; the count, the frames sent and any send
error go into the log's end record (``live_view``) and ``ffotsmc info``. A
viewer that is closed or unreachable mid-run costs its frames, never the run:
sending errors are caught in the sender thread, and closing waits at most
``close_timeout_s`` for the last batch.

Why a thread and not a process: the sender is mostly Rerun's own Rust code
(batching, encoding, gRPC run in Rerun's threads); the Python part per batch is
about 60 calls. ``benchmarks/bench_live_view.py`` measures what it costs the
lock-step loop per tick and the real-time loop's period jitter with and
without it.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.viewer import rerun_layout as L

#: How often the sender thread sends what the loop queued (s).
BATCH_S = 0.05
#: Rows of x, e, s, psi_hat, tau (and ee) per queued tick.
_ROW_FIELDS = ("x", "e", "s", "psi_hat", "tau")


@dataclass(frozen=True)
class LiveViewSpec:
    """Where a run's live view goes (picklable: ``compare`` hands it to its worker processes).

    ``connect``: gRPC URLs of viewers or servers (a spawned viewer and ``--serve``
    become URLs before the run); ``save``: an .rrd file.
    """

    connect: tuple[str, ...] = ()
    save: Path | None = None
    rate_hz: float = 50.0
    #: Ticks the queue holds before it drops (about 5 s at 50 Hz).
    queue_size: int = 256
    close_timeout_s: float = 5.0

    def for_variant(self, variant: str) -> LiveViewSpec:
        """One run of several (``compare``): its own .rrd file, ``NAME-VARIANT.rrd``."""
        if self.save is None:
            return self
        return replace(self, save=self.save.with_name(f"{self.save.stem}-{variant}{self.save.suffix}"))


@dataclass
class LiveViewStats:
    """What the view did, for the end record."""

    rate_hz: float
    every: int
    frames_queued: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    send_errors: int = 0
    error: str = ""
    notes: list[str] = field(default_factory=list)

    def record(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "rate_hz": self.rate_hz,
            "every_ticks": self.every,
            "frames_sent": self.frames_sent,
            "frames_dropped": self.frames_dropped,
            "send_errors": self.send_errors,
        }
        if self.error:
            out["error"] = self.error
        if self.notes:
            out["notes"] = self.notes
        return out


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")


class LiveView:
    """The live view of one run (module docstring). ``start`` opens the sinks; the
    instance is then the per-tick hook; ``close`` returns the end-record entry."""

    def __init__(
        self,
        spec: LiveViewSpec,
        *,
        name: str,
        variant: str,
        joint_names: list[str],
        revolute: list[bool],
        h: float,
        wall_clock: bool,
        metadata: dict[str, str],
        ref_x: NDArray[np.float64],
        ref_ee: NDArray[np.float64] | None,
    ) -> None:
        self.spec = spec
        self.name, self.variant = name, variant
        self.n = len(joint_names)
        self.ref_x, self.ref_ee = ref_x, ref_ee
        self.h = h
        self.every = max(1, round(1.0 / (spec.rate_hz * h))) if spec.rate_hz > 0 else 1
        self.stats = LiveViewStats(rate_hz=1.0 / (self.every * h), every=self.every)
        self._meta = metadata
        self._joint_names, self._revolute, self._wall = list(joint_names), list(revolute), wall_clock
        self._queue: collections.deque[tuple] = collections.deque()
        self._limit = max(1, int(spec.queue_size))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rec: Any = None
        self._pairs: list[tuple[int, Any]] = []
        self._closed = False

    # --- setup (before the loop) -------------------------------------------------------

    def start(self) -> LiveView:
        """Open the sinks, send the blueprint, the URDF and the reference path; start the sender."""
        import rerun as rr

        notes = self.stats.notes
        tree = None
        if self._meta.get("urdf"):
            tree = L.load_urdf_tree(Path(self._meta["urdf"]), notes)
        self.layout = L.Layout(
            joint_names=self._joint_names,
            revolute=self._revolute,
            has_ee=self.ref_ee is not None,
            feedback_age=self._wall,
            robot_root=f"/robot/{tree.name}" if tree is not None else None,
            root_frame=tree.root_link().name if tree is not None else None,
        )
        rec = rr.RecordingStream("ffotsmc")
        sinks: list[Any] = [rr.GrpcSink(url) for url in self.spec.connect]
        if self.spec.save is not None:
            self.spec.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.spec.save)))
        rec.set_sinks(*sinks, default_blueprint=L.blueprint(self.layout))
        rec.send_recording_name(f"{self.name} {self.variant} (live)")
        L.log_styles(rec, self.layout)
        if tree is not None:
            tree.log_urdf_to_recording(rec)
            self._pairs = L.joint_map(tree, self._meta.get("urdf_joint_names", ""), self._joint_names, notes)
        if self.layout.has_ee:
            L.log_end_effector_static(rec, self.layout.root_frame, {"ee_d": self.ref_ee})
        rec.log(
            "/run/info",
            rr.TextDocument(
                f"{self.name}, {self.variant}: live at {self.stats.rate_hz:g} Hz (every {self.every} ticks)",
                media_type="text/plain",
            ),
            static=True,
        )
        self._rec = rec
        self._thread = threading.Thread(target=self._sender, name="ffotsmc-live-view", daemon=True)
        self._thread.start()
        return self

    # --- the loop's side ---------------------------------------------------------------

    def __call__(
        self,
        k: int,
        x: NDArray[np.float64],
        d: Any,
        tau: NDArray[np.float64],
        ee: NDArray[np.float64] | None,
        period_s: float,
        compute_s: float,
        feedback_age_s: float,
    ) -> None:
        """Per tick, in the loop's thread: keep every ``every``-th tick, never wait."""
        if k % self.every:
            return
        q = self._queue
        if len(q) >= self._limit:
            self.stats.frames_dropped += 1
            return
        parts = (x, d.e, d.s, d.psi_hat, tau) if ee is None else (x, d.e, d.s, d.psi_hat, tau, ee)
        q.append((k, np.concatenate(parts), period_s, compute_s, feedback_age_s))
        self.stats.frames_queued += 1

    # --- the sender thread ---------------------------------------------------------------

    def _sender(self) -> None:
        while not self._stop.wait(BATCH_S):
            self._send_batch()
        self._send_batch()

    def _send_batch(self) -> None:
        q = self._queue
        items = []
        while q:
            items.append(q.popleft())
        if not items or self._rec is None:
            return
        try:
            self._send(items)
            self.stats.frames_sent += len(items)
        except Exception as exc:  # noqa: BLE001 - a viewer's failure must never reach the loop
            self.stats.send_errors += 1
            if not self.stats.error:
                self.stats.error = _first_line(exc)

    def _send(self, items: list[tuple]) -> None:
        n = self.n
        k = np.array([it[0] for it in items], dtype=np.int64)
        rows = np.stack([it[1] for it in items])
        t = k * self.h
        cols: dict[str, NDArray] = {f: rows[:, i * n : (i + 1) * n] for i, f in enumerate(_ROW_FIELDS)}
        cols["x_d"] = self.ref_x[k]
        cols["period_s"] = np.array([it[2] for it in items])
        cols["compute_s"] = np.array([it[3] for it in items])
        cols["feedback_age_s"] = np.array([it[4] for it in items])
        rec = self._rec
        L.send_signals(rec, self.layout, t, k, cols)
        if self._pairs:
            L.send_robot(rec, self._pairs, t, k, cols["x"])
        if self.ref_ee is not None and rows.shape[1] == 5 * n + 3:
            L.send_end_effector(rec, t, k, {"ee": rows[:, 5 * n :], "ee_d": self.ref_ee[k]})

    # --- the end -----------------------------------------------------------------------

    def close(self) -> dict[str, Any]:
        """Stop the sender after its last batch, flush (bounded), disconnect; the end-record entry."""
        if self._closed:
            return self.stats.record()
        self._closed = True
        self._stop.set()
        deadline = time.monotonic() + self.spec.close_timeout_s
        if self._thread is not None:
            self._thread.join(timeout=self.spec.close_timeout_s)
            if self._thread.is_alive():
                self.stats.notes.append("the sender was still busy when the run closed its log")
        self.stats.frames_dropped += len(self._queue)  # left unsent by a stuck sender
        self._queue.clear()
        rec = self._rec
        if rec is not None:
            try:
                rec.flush(timeout_sec=max(0.1, deadline - time.monotonic()))
            except Exception as exc:  # noqa: BLE001 - a viewer that went away: noted, not raised
                self.stats.send_errors += 1
                if not self.stats.error:
                    self.stats.error = _first_line(exc)
            with contextlib.suppress(Exception):
                rec.disconnect()
        return self.stats.record()


__all__ = ["BATCH_S", "LiveView", "LiveViewSpec", "LiveViewStats"]
