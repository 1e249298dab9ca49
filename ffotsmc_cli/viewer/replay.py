"""Replay a run log in Rerun: the arm in 3D, the controller's signals, the loop timing.

The entities and the blueprint are those of the live view (``rerun_layout.py``),
so a run watched live and replayed afterwards look alike. Everything goes out
as whole columns, one call per entity, so a 37.5 s log of a 7-joint arm
(18,750 ticks) is sent in under a second. This module also holds what both
need around Rerun: its executable, the gRPC address forms, the local web server.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ffotsmc_cli.logs import RunLog
from ffotsmc_cli.viewer import rerun_layout as L


class ReplayError(RuntimeError):
    """A replay that cannot start (no viewer, no display, a server that failed); one line."""


@dataclass
class ReplaySummary:
    """What a replay sent, for the CLI's report and the tests."""

    samples: int
    joints: int
    robot: str | None  # URDF robot name, when the 3D arm was sent
    entities: list[str] = field(default_factory=list)
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)


def _has_feedback_age(log: RunLog) -> bool:
    fb = log.data["feedback_age_s"]
    return bool(fb.size and np.any(fb[np.isfinite(fb)] != 0))


def log_layout(log: RunLog, tree: Any | None) -> L.Layout:
    """The view layout of a log (with the URDF tree when the 3D arm is shown)."""
    return L.Layout(
        joint_names=list(log.joint_names[: log.n_joints]),
        revolute=list(log.revolute),
        has_ee=log.has_ee,
        feedback_age=_has_feedback_age(log),
        robot_root=f"/robot/{tree.name}" if tree is not None else None,
        root_frame=tree.root_link().name if tree is not None else None,
        signals=frozenset(log.joint_signals),
    )


def send_log(log: RunLog, rec: Any, summary: ReplaySummary, urdf_tree: Any | None) -> None:
    """Send the whole log to ``rec`` (sinks already attached), column by column."""
    import rerun as rr

    layout = log_layout(log, urdf_tree)
    t = log.data["t"].astype(np.float64)
    k = log.data["k"].astype(np.int64)
    summary.entities += L.log_styles(rec, layout)
    L.send_signals(rec, layout, t, k, log.data)
    over = np.flatnonzero(log.data["overrun"] != 0)
    if over.size:
        # Overruns as markers on the period plot, only where they happened.
        path = "/timing/period/overrun"
        marker = rr.SeriesPoints(names="overrun", colors=[(220, 40, 40)], marker_sizes=[4.0])
        rec.log(path, marker, static=True)
        rec.send_columns(
            path,
            indexes=[rr.TimeColumn(L.TIMELINE, duration=t[over]), rr.TimeColumn("tick", sequence=k[over])],
            columns=rr.Scalars.columns(scalars=log.data["period_s"][over] * 1e3),
        )
        summary.entities.append(path)

    if urdf_tree is not None:
        urdf_tree.log_urdf_to_recording(rec)
        summary.robot = urdf_tree.name
        pairs = L.joint_map(
            urdf_tree, log.meta.get("urdf_joint_names", ""), layout.joint_names, summary.notes
        )
        summary.entities += L.send_robot(rec, pairs, t, k, log.data["x"])
    if log.has_ee:
        summary.entities += L.log_end_effector_static(
            rec, layout.root_frame, {"ee": log.data["ee"], "ee_d": log.data["ee_d"]}
        )
        L.send_end_effector(rec, t, k, log.data)

    from ffotsmc_cli.analysis.info import render_info, summarize

    rec.log("/run/info", rr.TextDocument(render_info(summarize(log)), media_type="text/plain"), static=True)
    if log.config_text:
        rec.log("/run/config", rr.TextDocument(log.config_text, media_type="text/plain"), static=True)


def rerun_executable() -> str:
    """The rerun CLI that ships with the installed rerun-sdk (its viewer and server)."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise ReplayError("the rerun command is not installed (pip install rerun-sdk)")
    return found


def has_display() -> bool:
    """Whether a native viewer window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def grpc_url(addr: str) -> str:
    """``9876``, ``host:9876`` or a full ``rerun+http://host:port/proxy`` URL -> the URL."""
    addr = addr.strip()
    if addr.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return addr
    if addr.isdigit():
        return f"rerun+http://127.0.0.1:{addr}/proxy"
    if addr.startswith(("http://", "https://")):
        scheme, rest = addr.split("://", 1)
        return f"rerun+{scheme}://{rest.rstrip('/').removesuffix('/proxy')}/proxy"
    return f"rerun+http://{addr.rstrip('/').removesuffix('/proxy')}/proxy"


def check_reachable(url: str, timeout_s: float = 3.0) -> None:
    """Fail early, in one line, when nothing listens at a gRPC URL (the SDK would retry, then
    print a traceback and several log lines)."""
    from urllib.parse import urlsplit

    parts = urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "http://", 1))
    host = parts.hostname or "127.0.0.1"
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:
        raise ReplayError(f"--connect: bad address {url!r}") from None
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ReplayError(f"--connect: no Rerun viewer or server at {url} ({exc.strerror or exc})") from None


class LocalWebServer:
    """``rerun --serve-web`` bound to 127.0.0.1 only: gRPC proxy plus web viewer.

    The SDK's own ``serve_grpc`` has no bind address in 0.41, and its web server
    listens on every interface; the CLI takes ``--bind``.
    """

    def __init__(self, grpc_port: int, web_port: int) -> None:
        self.grpc_port, self.web_port = grpc_port, web_port
        self.proc: subprocess.Popen | None = None
        self._err: Any = None

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        from urllib.parse import quote

        return f"http://127.0.0.1:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def start(self, timeout_s: float = 20.0) -> None:
        """Start the server; returns once both ports accept connections."""
        for port in (self.grpc_port, self.web_port):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    raise ReplayError(
                        f"port {port} on 127.0.0.1 is already in use "
                        "(choose others with --grpc-port/--web-port)"
                    )
        cmd = [
            rerun_executable(),
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--port",
            str(self.grpc_port),
            "--web-viewer-port",
            str(self.web_port),
        ]
        # Its log goes to a file, not a pipe: a pipe nobody reads would fill and stall the server.
        self._err = tempfile.TemporaryFile()  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            preexec_fn=_die_with_parent,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self._err.seek(0)
                err = self._err.read().decode(errors="replace")
                last = [ln for ln in err.splitlines() if ln.strip()][-1:] or ["no output"]
                raise ReplayError(f"rerun --serve-web exited with code {self.proc.returncode}: {last[0]}")
            if all(_port_open(p) for p in (self.grpc_port, self.web_port)):
                return
            time.sleep(0.1)
        self.stop()
        raise ReplayError(
            f"rerun --serve-web did not open ports {self.grpc_port}/{self.web_port} within {timeout_s:.0f} s"
        )

    def wait(self) -> int:
        assert self.proc is not None
        return self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._err is not None:
            self._err.close()
            self._err = None


def _die_with_parent() -> None:
    """In the server's child process: a SIGKILLed replay must not leave the server behind (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        with contextlib.suppress(OSError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def load_urdf(log: RunLog, notes: list[str]) -> Any | None:
    """The arm's URDF tree when the log describes one (``rerun_layout.load_tree_from_metadata``);
    else None (with a note)."""
    return L.load_tree_from_metadata(log.meta, notes)


def make_sinks(
    rec: Any,
    *,
    save: Path | None = None,
    connect: str | None = None,
    server: LocalWebServer | None = None,
    spawn: bool = False,
    spawn_port: int = 9876,
) -> list[Any]:
    """The Rerun sinks of the option words ``--save``, ``--connect``, ``--serve`` and a
    spawned viewer (ReplayError, one line, when none is chosen or a URL is unreachable)."""
    import rerun as rr

    sinks: list[Any] = []
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if connect is not None:
        url = grpc_url(connect)
        check_reachable(url)
        sinks.append(rr.GrpcSink(url))
    if server is not None:
        sinks.append(rr.GrpcSink(server.grpc_url))
    if spawn:
        rr.spawn(port=spawn_port, connect=False, executable_path=rerun_executable(), recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spawn_port}/proxy"))
    if not sinks:
        raise ReplayError("no sink: choose --save, --serve, --connect or a display for the viewer")
    return sinks


def replay(
    log: RunLog,
    *,
    save: Path | None = None,
    connect: str | None = None,
    server: LocalWebServer | None = None,
    spawn: bool = False,
    spawn_port: int = 9876,
) -> ReplaySummary:
    """Send ``log`` to the chosen sinks (any combination) and flush them."""
    import rerun as rr

    notes: list[str] = []
    tree = load_urdf(log, notes)
    bp = L.blueprint(log_layout(log, tree))
    rec = rr.RecordingStream("ffotsmc")
    sinks = make_sinks(rec, save=save, connect=connect, server=server, spawn=spawn, spawn_port=spawn_port)
    t0 = time.perf_counter()
    rec.set_sinks(*sinks, default_blueprint=bp)
    name = log.meta.get("name", log.path.stem)
    rec.send_recording_name(f"{name} {log.variant}")
    started = log.meta.get("started_utc")
    if started:
        try:
            from datetime import datetime

            rec.send_recording_start_time_nanos(int(datetime.fromisoformat(started).timestamp() * 1e9))
        except (ValueError, TypeError):
            pass
    summary = ReplaySummary(samples=log.samples, joints=log.n_joints, robot=None, notes=notes)
    send_log(log, rec, summary, tree)
    try:
        rec.flush()
    except RuntimeError as exc:  # a gRPC sink that went away mid-stream
        raise ReplayError(f"replay: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    rec.disconnect()  # closes the file sink (writes the .rrd footer) and the gRPC streams
    summary.seconds = time.perf_counter() - t0
    return summary


__all__ = [
    "LocalWebServer",
    "ReplayError",
    "ReplaySummary",
    "check_reachable",
    "grpc_url",
    "has_display",
    "load_urdf",
    "log_layout",
    "make_sinks",
    "replay",
    "rerun_executable",
    "send_log",
]
