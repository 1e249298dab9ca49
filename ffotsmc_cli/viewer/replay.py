"""Replay a run log in Rerun: the arm in 3D, the controller's signals, the loop timing.

Everything goes out as whole columns (``send_columns``), one call per entity,
so a 37.5 s log of a 7-joint arm (18,750 ticks) is sent in under a second
instead of the minutes that one ``log`` call per sample would take.

Layout (see :func:`blueprint`):

* 3D view (arm logs only): the URDF, posed by the measured joint positions x,
  the desired and actual end-effector paths as lines, and the end effector now.
* One tab per joint: x against x_d, e (eq. (5)), s (eq. (18)), psi_hat (eq.
  (16)) and tau (eq. (14)) over control time.
* Loop timing: period and controller compute time per tick (and feedback age
  and overruns when the log has them: hardware runs).

The 3D robot uses Rerun's own URDF support (``rerun.urdf.UrdfTree``, 0.41):
it loads the meshes and the fixed joint origins itself, and
``UrdfJoint.compute_transform_columns`` turns a whole column of joint values
into the parent-to-child transforms, named by the URDF's link frames, in one
call. Parsing the URDF here and logging per-link meshes would duplicate that
(mesh formats, mimic joints, origin conventions) for nothing.
"""

from __future__ import annotations

import contextlib
import json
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

#: Colours: measured/actual in orange, desired/reference in blue.
ACTUAL = (235, 125, 40)
DESIRED = (60, 130, 230)
OTHER = (120, 180, 90)

TIMELINE = "time"
#: The per-joint signal views, in tab order: (entity leaf, signals and labels, unit key).
SIGNAL_VIEWS: tuple[tuple[str, tuple[tuple[str, str, tuple[int, int, int]], ...], str], ...] = (
    ("x", (("x", "x", ACTUAL), ("x_d", "x_d", DESIRED)), "pos"),
    ("e", (("e", "e", ACTUAL),), "pos"),
    ("s", (("s", "s", ACTUAL),), "s"),
    ("psi_hat", (("psi_hat", "psi_hat", OTHER),), "psi"),
    ("tau", (("tau", "tau", ACTUAL),), "tau"),
)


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


def _safe(name: str) -> str:
    """An entity-path component for a joint name (Rerun paths split on '/')."""
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in name) or "joint"


def _units(revolute: bool) -> dict[str, str]:
    if revolute:
        return {"pos": "rad", "s": "rad/s", "psi": "rad/s^2", "tau": "N m"}
    return {"pos": "m", "s": "m/s", "psi": "m/s^2", "tau": "N"}


def _urdf_path(log: RunLog) -> Path | None:
    raw = log.meta.get("urdf", "")
    return Path(raw) if raw else None


def blueprint(log: RunLog, robot_root: str | None, root_frame: str | None) -> Any:
    """The view layout: 3D arm and timing on the left, one tab per joint on the right."""
    import rerun.blueprint as rrb

    joint_tabs = []
    for j, name in enumerate(log.joint_names[: log.n_joints]):
        units = _units(log.revolute[j] if j < len(log.revolute) else True)
        leaf = f"/joints/{_safe(name)}"
        views = []
        for sig, _series, unit in SIGNAL_VIEWS:
            title = "x vs x_d" if sig == "x" else sig
            views.append(rrb.TimeSeriesView(origin=f"{leaf}/{sig}", name=f"{name}: {title} ({units[unit]})"))
        joint_tabs.append(rrb.Vertical(*views, name=name))
    timing = [
        rrb.TimeSeriesView(origin="/timing/period", name="loop period (ms)"),
        rrb.TimeSeriesView(origin="/timing/compute", name="controller compute time (us)"),
    ]
    if _has_feedback_age(log):
        timing.append(rrb.TimeSeriesView(origin="/timing/feedback_age", name="feedback age (ms)"))
    signals = joint_tabs[0] if len(joint_tabs) == 1 else rrb.Tabs(*joint_tabs, name="joints")
    run_doc = rrb.TextDocumentView(origin="/run/info", name="run")
    if robot_root is not None or log.has_ee:
        contents = ["+ /robot/**"]
        if robot_root is not None:
            # The URDF loader logs collision meshes too; the visual ones are the arm.
            contents.append(f"- {robot_root}/collision_geometries/**")
        spatial = rrb.Spatial3DView(
            origin="/robot",
            contents=contents,
            name="arm at measured x; end-effector path: actual orange, desired blue",
            # Everything is placed relative to the URDF's root link (the base frame of
            # the end-effector positions); without a URDF, the entity tree's own frame.
            spatial_information=rrb.SpatialInformation(target_frame=root_frame) if root_frame else None,
        )
        left = rrb.Vertical(spatial, *timing, row_shares=[4] + [1] * len(timing))
        right = rrb.Tabs(signals, run_doc)
        layout = rrb.Horizontal(left, right, column_shares=[2, 3])
    else:
        left = rrb.Vertical(*timing, run_doc)
        layout = rrb.Horizontal(signals, left, column_shares=[3, 2])
    return rrb.Blueprint(
        layout,
        # Collapsed: the play controls and time slider without the stream tree.
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )


def _has_feedback_age(log: RunLog) -> bool:
    fb = log.data["feedback_age_s"]
    return bool(fb.size and np.any(fb[np.isfinite(fb)] != 0))


def send_log(log: RunLog, rec: Any, summary: ReplaySummary, urdf_tree: Any | None) -> None:
    """Send the whole log to ``rec`` (sinks already attached), column by column."""
    import rerun as rr

    n = log.samples
    t = log.data["t"].astype(np.float64)
    k = log.data["k"].astype(np.int64)
    index = [rr.TimeColumn(TIMELINE, duration=t), rr.TimeColumn("tick", sequence=k)]

    def scalars(path: str, values: np.ndarray, label: str, color: tuple[int, int, int]) -> None:
        rec.log(path, rr.SeriesLines(names=label, colors=[color]), static=True)
        if n:
            rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
        summary.entities.append(path)

    for j, name in enumerate(log.joint_names[: log.n_joints]):
        leaf = f"/joints/{_safe(name)}"
        for sig, series, _unit in SIGNAL_VIEWS:
            for field_name, label, color in series:
                path = f"{leaf}/{sig}" if len(series) == 1 else f"{leaf}/{sig}/{field_name}"
                scalars(path, log.data[field_name][:, j], label, color)

    scalars("/timing/period", log.data["period_s"] * 1e3, "period", ACTUAL)
    scalars("/timing/compute", log.data["compute_s"] * 1e6, "compute", ACTUAL)
    if _has_feedback_age(log):
        scalars("/timing/feedback_age", log.data["feedback_age_s"] * 1e3, "feedback age", ACTUAL)
    over = np.flatnonzero(log.data["overrun"] != 0)
    if over.size:
        # Overruns as markers on the period plot, only where they happened.
        path = "/timing/period/overrun"
        marker = rr.SeriesPoints(names="overrun", colors=[(220, 40, 40)], marker_sizes=[4.0])
        rec.log(path, marker, static=True)
        rec.send_columns(
            path,
            indexes=[rr.TimeColumn(TIMELINE, duration=t[over]), rr.TimeColumn("tick", sequence=k[over])],
            columns=rr.Scalars.columns(scalars=log.data["period_s"][over] * 1e3),
        )
        summary.entities.append(path)

    if urdf_tree is not None:
        _send_robot(log, rec, urdf_tree, index, summary)
    if log.has_ee:
        _send_end_effector(log, rec, urdf_tree, summary)

    from ffotsmc_cli.analysis.info import render_info, summarize

    rec.log("/run/info", rr.TextDocument(render_info(summarize(log)), media_type="text/plain"), static=True)
    if log.config_text:
        rec.log("/run/config", rr.TextDocument(log.config_text, media_type="text/plain"), static=True)


def _joint_map(log: RunLog, tree: Any, summary: ReplaySummary) -> list[tuple[int, Any]]:
    """(column of x, URDF joint) pairs: by the names the backend logged, else in URDF order."""
    try:
        names = json.loads(log.meta.get("urdf_joint_names", "") or "null") or log.joint_names
    except ValueError:
        names = log.joint_names
    pairs = []
    for j, name in enumerate(names[: log.n_joints]):
        joint = tree.get_joint_by_name(name)
        if joint is not None and joint.joint_type != "fixed":
            pairs.append((j, joint))
    if len(pairs) == log.n_joints:
        return pairs
    movable = [jt for jt in tree.joints() if jt.joint_type in ("revolute", "continuous", "prismatic")]
    if len(movable) >= log.n_joints:
        summary.notes.append("joint names do not match the URDF; its first movable joints are used in order")
        return list(enumerate(movable[: log.n_joints]))
    summary.notes.append(
        f"the URDF has {len(movable)} movable joints, the log {log.n_joints}; 3D arm not posed"
    )
    return []


def _send_robot(log: RunLog, rec: Any, tree: Any, index: list, summary: ReplaySummary) -> None:
    import rerun as rr

    tree.log_urdf_to_recording(rec)
    summary.robot = tree.name
    x = log.data["x"]
    finite = np.isfinite(x).all(axis=1)
    if not finite.all():
        # A diverged run's last tick: a transform cannot be computed from inf/NaN.
        t = log.data["t"][finite]
        kk = log.data["k"][finite].astype(np.int64)
        index = [rr.TimeColumn(TIMELINE, duration=t), rr.TimeColumn("tick", sequence=kk)]
        x = x[finite]
    if not len(x):
        return
    for j, joint in _joint_map(log, tree, summary):
        # clamp=False: show what the arm did, even past a limit the URDF states.
        cols = joint.compute_transform_columns(x[:, j].tolist(), clamp=False)
        path = f"/tf/{_safe(joint.name)}"
        rec.send_columns(path, indexes=index, columns=cols)
        summary.entities.append(path)


def _send_end_effector(log: RunLog, rec: Any, tree: Any | None, summary: ReplaySummary) -> None:
    import rerun as rr

    frame = tree.root_link().name if tree is not None else None
    t = log.data["t"]
    k = log.data["k"].astype(np.int64)
    for key, label, color in (("ee_d", "desired", DESIRED), ("ee", "actual", ACTUAL)):
        pts = log.data[key]
        ok = np.isfinite(pts).all(axis=1)
        if not ok.any():
            continue
        base = f"/robot/end_effector/{label}"
        if frame:
            # The positions are in the base frame, i.e. the URDF's root link.
            rec.log(f"{base}_path", rr.CoordinateFrame(frame), static=True)
            rec.log(base, rr.CoordinateFrame(frame), static=True)
        rec.log(f"{base}_path", rr.LineStrips3D([pts[ok]], colors=[color], radii=[0.002]), static=True)
        rec.log(base, rr.Points3D.from_fields(colors=[color], radii=[0.012]), static=True)
        rec.send_columns(
            base,
            indexes=[rr.TimeColumn(TIMELINE, duration=t[ok]), rr.TimeColumn("tick", sequence=k[ok])],
            columns=rr.Points3D.columns(positions=pts[ok]),
        )
        summary.entities += [f"{base}_path", base]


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
    """The arm's URDF tree when the log names one that exists; else None (with a note)."""
    path = _urdf_path(log)
    if path is None:
        return None
    if not path.is_file():
        notes.append(f"URDF {path} not found here; replaying without the 3D arm")
        return None
    import rerun as rr

    try:
        # Entities under /robot, so the 3D view's contents are one subtree.
        return rr.urdf.UrdfTree.from_file_path(path, entity_path_prefix="robot")
    except Exception as exc:  # the Rust loader raises plain exceptions with a message
        notes.append(
            f"URDF {path} could not be loaded ({str(exc).splitlines()[0] if str(exc) else exc}); "
            "replaying without the 3D arm"
        )
        return None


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
    robot_root = f"/robot/{tree.name}" if tree is not None else None
    root_frame = tree.root_link().name if tree is not None else None
    bp = blueprint(log, robot_root, root_frame)
    rec = rr.RecordingStream("ffotsmc")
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
    "blueprint",
    "check_reachable",
    "grpc_url",
    "has_display",
    "load_urdf",
    "replay",
    "rerun_executable",
    "send_log",
]
