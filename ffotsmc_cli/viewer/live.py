"""Watch a run while it runs: the live Rerun view of ``run`` and ``compare``.

The loop calls the view once per tick (``Session.log``); the view keeps every
``every``-th tick (``rate_hz``, default 50 Hz: the 3D arm and the plots move
smoothly, and a 2 ms loop pays for one tick in ten) and writes it as one
fixed-size row of float64 into a pipe to a child process
(``viewer/live_sender.py``), which sends batches of rows to the sinks as columns
under the replay's entities and blueprint (``rerun_layout.py``): viewers or
servers over gRPC, and/or an .rrd file; and/or serves them to Foxglove on a
WebSocket bound to 127.0.0.1 (``foxglove_live.py``).

The pipe is the bounded queue (1 MiB where Linux allows, else 64 KiB: seconds
of rows). Its write end is non-blocking, and a row is smaller than ``PIPE_BUF``,
so a write either puts the whole row in or fails at once: a full pipe (the
sender fell behind, or is stuck on a viewer) drops the tick and counts it, and
the loop's thread never waits for the sender, the network or a viewer. A
sender that died costs its frames, never the run. The frames sent and dropped
and any send error go into the log's end record (``live_view``) and
``ffotsmc info``; closing waits at most ``close_timeout_s`` for the last batch.

Why a process and not a thread: a sender thread holds the GIL for the ~60
``send_columns`` calls of every batch, and the real-time loop then waits for it
at its release; measured with ``benchmarks/bench_live_view.py`` (period jitter
p99 0.35-0.6 ms with a thread, on this 2-core machine), which also measures the
cost per tick in the lock-step loop. Why a raw pipe and not
``multiprocessing.Queue``: that queue pickles in a feeder thread of the
loop's own process (the GIL again) and its ``put`` takes a lock. The child is
started before the loop raises its own priority, and sets normal scheduling
for itself.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import struct
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.viewer.live_sender import row_fields

#: What the sender needs of the run's metadata for the 3D arm and /tf.
_URDF_KEYS = ("urdf", "robot_description", "urdf_joint_names", "end_effector_link", "end_effector_offset_m")
#: How long the view waits for its sender to start (s).
READY_TIMEOUT_S = 60.0
#: Linux's fcntl to resize a pipe (fcntl.F_SETPIPE_SZ where the module has it).
_F_SETPIPE_SZ = 1031


@dataclass(frozen=True)
class LiveViewSpec:
    """Where a run's live view goes (picklable: ``compare`` hands it to its worker processes).

    ``connect``: gRPC URLs of viewers or servers (a spawned viewer and ``--serve``
    become URLs before the run); ``save``: an .rrd file; ``foxglove_port``: a
    Foxglove WebSocket server on 127.0.0.1.
    """

    connect: tuple[str, ...] = ()
    save: Path | None = None
    rate_hz: float = 50.0
    #: Serve the live signals to Foxglove on ws://127.0.0.1:PORT (``foxglove_live.py``).
    foxglove_port: int | None = None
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


class LiveViewError(RuntimeError):
    """A live view that cannot start (one line)."""


class LiveView:
    """The live view of one run (module docstring). ``start`` starts the sender; the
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
        signals: tuple[str, ...] = ("x", "xdot", "x_d", "e", "s", "psi_hat", "tau"),
    ) -> None:
        self.spec = spec
        self.n = n = len(joint_names)
        self.ref_x, self.ref_ee = ref_x, ref_ee
        self.every = max(1, round(1.0 / (spec.rate_hz * h))) if spec.rate_hz > 0 else 1
        self.stats = LiveViewStats(rate_hz=1.0 / (self.every * h), every=self.every)
        self.row_bytes = 8 * sum(w for _f, w in row_fields(n))
        if self.row_bytes > select.PIPE_BUF:
            raise LiveViewError(
                f"live view: {n} joints make a row larger than one pipe write; at most 80 joints"
            )
        self._cfg = {
            "name": name,
            "variant": variant,
            "n_joints": n,
            "joint_names": list(joint_names),
            "revolute": list(revolute),
            "h": h,
            "wall_clock": wall_clock,
            "has_ee": ref_ee is not None,
            "metadata": {k: metadata[k] for k in _URDF_KEYS if metadata.get(k)},
            "connect": list(spec.connect),
            "save": str(spec.save) if spec.save is not None else "",
            "foxglove_port": spec.foxglove_port,
            "rate_hz": self.stats.rate_hz,
            "every": self.every,
            "close_timeout_s": spec.close_timeout_s,
            "signals": list(signals),
        }
        # A controller without s or psi_hat (a baseline) sends NaN in their place.
        self._has_s, self._has_psi = "s" in signals, "psi_hat" in signals
        self._head = struct.Struct("<4d")
        self._nan3 = np.full(3, math.nan).tobytes()
        self._nan_n = np.full(n, math.nan).tobytes()
        self._proc: subprocess.Popen | None = None
        self._fd = -1
        self._err: Any = None
        self._closed = False

    def start(self) -> LiveView:
        """Start the sender and hand it the run's description and reference path."""
        import ffotsmc_cli

        ref = self.ref_ee[:: self.every] if self.ref_ee is not None else None
        self._cfg["ref_rows"] = 0 if ref is None else len(ref)
        pkg_root = str(Path(ffotsmc_cli.__file__).resolve().parents[1])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH", "")) if p)
        self._err = tempfile.TemporaryFile()  # noqa: SIM115 - closed in close()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "ffotsmc_cli.viewer.live_sender"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
            env=env,
        )
        assert self._proc.stdin is not None
        fd = self._proc.stdin.fileno()
        with contextlib.suppress(OSError):
            import fcntl

            fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", _F_SETPIPE_SZ), 1 << 20)
        head = json.dumps(self._cfg).encode() + b"\n"
        try:
            os.write(fd, head)  # blocking: the sender reads it first thing
            if ref is not None:
                data = np.ascontiguousarray(ref, dtype="<f8").tobytes()
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
        except OSError as exc:
            self.close()
            raise LiveViewError(f"live view: the sender did not start ({exc})") from None
        if not self._wait_ready():
            self.close()
            raise LiveViewError(f"live view: the sender did not start: {self._last_error_line()}")
        os.set_blocking(fd, False)
        self._fd = fd
        return self

    def _wait_ready(self) -> bool:
        """Wait (bounded) for the sender's ``ready``: its imports and sinks are done before
        the loop starts, so they neither compete with the first ticks nor fail unseen."""
        assert self._proc is not None and self._proc.stdout is not None
        out = self._proc.stdout
        ready, _, _ = select.select([out], [], [], READY_TIMEOUT_S)
        return bool(ready) and out.readline().strip() == b"ready"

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
        ref_ee = self.ref_ee
        row = b"".join(
            (
                self._head.pack(k, period_s, compute_s, feedback_age_s),
                x.tobytes(),
                self.ref_x[k].tobytes(),
                d.e.tobytes(),
                d.s.tobytes() if self._has_s else self._nan_n,
                d.psi_hat.tobytes() if self._has_psi else self._nan_n,
                tau.tobytes(),
                self._nan3 if ee is None else ee.tobytes(),
                self._nan3 if ref_ee is None else ref_ee[k].tobytes(),
            )
        )
        if len(row) != self.row_bytes or self._fd < 0:  # not float64 arrays, or no sender
            self.stats.frames_dropped += 1
            return
        try:
            os.write(self._fd, row)
        except BlockingIOError:  # the pipe is full: the sender is behind
            self.stats.frames_dropped += 1
            return
        except OSError:  # the sender is gone
            self.stats.frames_dropped += 1
            self._fd = -1
            return
        self.stats.frames_queued += 1

    def close(self) -> dict[str, Any]:
        """End of input for the sender; wait (bounded) for its last batch and statistics."""
        if self._closed:
            return self.stats.record()
        self._closed = True
        proc, st = self._proc, self.stats
        self._fd = -1
        if proc is not None:
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
                proc.stdin = None  # communicate() must not flush the closed pipe
            try:
                out, _ = proc.communicate(timeout=self.spec.close_timeout_s + 5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
                st.notes.append("the sender did not finish in time and was stopped")
            got: dict[str, Any] = {}
            with contextlib.suppress(ValueError, IndexError):
                got = json.loads(out.decode().strip().splitlines()[-1])
            st.frames_sent = int(got.get("frames_sent", 0))
            st.send_errors += int(got.get("send_errors", 0))
            st.error = st.error or str(got.get("error", ""))
            st.notes += [str(n) for n in got.get("notes", [])]
            if not got:
                st.notes.append(f"the sender ended with code {proc.returncode}: {self._last_error_line()}")
            # Queued but never sent: in the pipe when the sender died.
            st.frames_dropped += max(0, st.frames_queued - st.frames_sent)
        if self._err is not None:
            self._err.close()
            self._err = None
        return st.record()

    def _last_error_line(self) -> str:
        if self._err is None:
            return "no output"
        self._err.seek(0)
        lines = [ln for ln in self._err.read().decode(errors="replace").splitlines() if ln.strip()]
        return lines[-1][:200] if lines else "no output"


__all__ = ["LiveView", "LiveViewError", "LiveViewSpec", "LiveViewStats"]
