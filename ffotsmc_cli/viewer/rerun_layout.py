"""What a run looks like in Rerun, shared by the replay of a log and the live view of a run.

Both send the same entities under the same blueprint, so a recording made live
and one replayed from the log look alike:

* 3D view (arms with a URDF): the URDF under ``/robot``, posed by the measured x
  (``/tf/<joint>``), the end effector now (actual orange, desired blue) and the
  end-effector paths as lines.
* One tab per joint: x against x_d, e (eq. (5)), s (eq. (18)), psi_hat (eq.
  (16)) and tau (eq. (14)) over control time (``/joints/<joint>/...``); a
  controller without s or psi_hat (a baseline) gets the views of what it has.
* Loop timing: period and controller compute time per tick (and feedback age
  on hardware runs).

Everything is sent as columns (``send_columns``): the replay sends a whole log
in one call per entity, the live view a batch of decimated ticks per call.

The 3D robot uses Rerun's own URDF support (``rerun.urdf.UrdfTree``, 0.41): it
loads the meshes and fixed joint origins, and ``UrdfJoint.compute_transform_columns``
turns a column of joint values into the parent-to-child transforms named by the
URDF's link frames.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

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
#: The per-joint fields the views need, in send order.
JOINT_FIELDS = ("x", "x_d", "e", "s", "psi_hat", "tau")
#: Timing entities: (path, field, scale, label).
TIMING = (
    ("/timing/period", "period_s", 1e3, "period"),
    ("/timing/compute", "compute_s", 1e6, "compute"),
)
FEEDBACK_AGE = ("/timing/feedback_age", "feedback_age_s", 1e3, "feedback age")


@dataclass(frozen=True)
class Layout:
    """What decides the entities and the blueprint of a run's view."""

    joint_names: list[str]
    revolute: list[bool]
    has_ee: bool
    feedback_age: bool
    #: ``/robot/<name>`` of the URDF's entities and its root link (the base frame), if any.
    robot_root: str | None = None
    root_frame: str | None = None
    #: The joint signals the run has (a controller declares its own, ``control/base.py``):
    #: a view whose signals it lacks (s and psi_hat of a PID run) is left out.
    signals: frozenset[str] = frozenset(JOINT_FIELDS)

    @property
    def views(self) -> list[tuple[str, tuple[tuple[str, str, tuple[int, int, int]], ...], str]]:
        """The :data:`SIGNAL_VIEWS` the run has every signal of."""
        return [v for v in SIGNAL_VIEWS if all(f in self.signals for f, _, _ in v[1])]


def safe(name: str) -> str:
    """An entity-path component for a joint name (Rerun paths split on '/')."""
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in name) or "joint"


def _units(revolute: bool) -> dict[str, str]:
    if revolute:
        return {"pos": "rad", "s": "rad/s", "psi": "rad/s^2", "tau": "N m"}
    return {"pos": "m", "s": "m/s", "psi": "m/s^2", "tau": "N"}


def joint_entities(layout: Layout) -> list[tuple[str, str, int, str, tuple[int, int, int]]]:
    """(entity path, field, joint column, label, colour) of every per-joint series."""
    out = []
    for j, name in enumerate(layout.joint_names):
        leaf = f"/joints/{safe(name)}"
        for sig, series, _unit in layout.views:
            for field_name, label, color in series:
                path = f"{leaf}/{sig}" if len(series) == 1 else f"{leaf}/{sig}/{field_name}"
                out.append((path, field_name, j, label, color))
    return out


def timing_entities(layout: Layout) -> tuple[tuple[str, str, float, str], ...]:
    return TIMING + ((FEEDBACK_AGE,) if layout.feedback_age else ())


def blueprint(layout: Layout) -> Any:
    """The view layout: 3D arm and timing on the left, one tab per joint on the right."""
    import rerun.blueprint as rrb

    joint_tabs = []
    for j, name in enumerate(layout.joint_names):
        units = _units(layout.revolute[j] if j < len(layout.revolute) else True)
        leaf = f"/joints/{safe(name)}"
        views = []
        for sig, _series, unit in layout.views:
            title = "x vs x_d" if sig == "x" else sig
            views.append(rrb.TimeSeriesView(origin=f"{leaf}/{sig}", name=f"{name}: {title} ({units[unit]})"))
        joint_tabs.append(rrb.Vertical(*views, name=name))
    timing = [
        rrb.TimeSeriesView(origin="/timing/period", name="loop period (ms)"),
        rrb.TimeSeriesView(origin="/timing/compute", name="controller compute time (us)"),
    ]
    if layout.feedback_age:
        timing.append(rrb.TimeSeriesView(origin="/timing/feedback_age", name="feedback age (ms)"))
    signals = joint_tabs[0] if len(joint_tabs) == 1 else rrb.Tabs(*joint_tabs, name="joints")
    run_doc = rrb.TextDocumentView(origin="/run/info", name="run")
    if layout.robot_root is not None or layout.has_ee:
        contents = ["+ /robot/**"]
        if layout.robot_root is not None:
            # The URDF loader logs collision meshes too; the visual ones are the arm.
            contents.append(f"- {layout.robot_root}/collision_geometries/**")
        frame = layout.root_frame
        spatial = rrb.Spatial3DView(
            origin="/robot",
            contents=contents,
            name="arm at measured x; end-effector path: actual orange, desired blue",
            # Everything is placed relative to the URDF's root link (the base frame of
            # the end-effector positions); without a URDF, the entity tree's own frame.
            spatial_information=rrb.SpatialInformation(target_frame=frame) if frame else None,
        )
        left = rrb.Vertical(spatial, *timing, row_shares=[4] + [1] * len(timing))
        right = rrb.Tabs(signals, run_doc)
        layout_ = rrb.Horizontal(left, right, column_shares=[2, 3])
    else:
        left = rrb.Vertical(*timing, run_doc)
        layout_ = rrb.Horizontal(signals, left, column_shares=[3, 2])
    return rrb.Blueprint(
        layout_,
        # Collapsed: the play controls and time slider without the stream tree.
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )


def log_styles(rec: Any, layout: Layout) -> list[str]:
    """The static series styles (names, colours) of every scalar entity; returns the paths."""
    import rerun as rr

    paths = []
    for path, _field, _j, label, color in joint_entities(layout):
        rec.log(path, rr.SeriesLines(names=label, colors=[color]), static=True)
        paths.append(path)
    for path, _field, _scale, label in timing_entities(layout):
        rec.log(path, rr.SeriesLines(names=label, colors=[ACTUAL]), static=True)
        paths.append(path)
    return paths


def send_signals(rec: Any, layout: Layout, t: NDArray, k: NDArray, cols: Mapping[str, NDArray]) -> None:
    """Send the per-joint and timing series of ticks ``k`` at control times ``t``.

    ``cols`` maps the JOINT_FIELDS to (N, n) arrays and the timing fields to (N,).
    """
    import rerun as rr

    if not len(t):
        return
    index = [rr.TimeColumn(TIMELINE, duration=t), rr.TimeColumn("tick", sequence=k)]
    for path, field_name, j, _label, _color in joint_entities(layout):
        rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=cols[field_name][:, j]))
    for path, field_name, scale, _label in timing_entities(layout):
        rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=cols[field_name] * scale))


# --- the 3D arm -------------------------------------------------------------------------


def load_urdf_tree(path: Path, notes: list[str]) -> Any | None:
    """Rerun's URDF tree of ``path`` (entities under /robot), or None with a note."""
    if not path.is_file():
        notes.append(f"URDF {path} not found here; no 3D arm")
        return None
    import rerun as rr

    try:
        return rr.urdf.UrdfTree.from_file_path(path, entity_path_prefix="robot")
    except Exception as exc:  # the Rust loader raises plain exceptions with a message
        notes.append(
            f"URDF {path} could not be loaded ({str(exc).splitlines()[0] if str(exc) else exc}); no 3D arm"
        )
        return None


def load_tree_from_metadata(meta: dict[str, str], notes: list[str]) -> Any | None:
    """Rerun's URDF tree of a run's arm: the ``robot_description`` the plant logged
    (its locked joints fixed, meshes by absolute path, an MJCF model's tree) from a
    temporary copy, else the file named by ``urdf``; None (with a note) without one."""
    text = meta.get("robot_description", "")
    if text:
        import atexit
        import shutil
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="ffotsmc-urdf-"))
        # Rerun loads the meshes when the tree is logged: the copy lives until exit.
        atexit.register(shutil.rmtree, folder, True)
        name = Path(meta.get("urdf", "") or "robot.urdf").stem or "robot"
        path = folder / f"{name}.urdf"
        path.write_text(_plain_mesh_paths(text))
        return load_urdf_tree(path, notes)
    raw = meta.get("urdf", "")
    return load_urdf_tree(Path(raw), notes) if raw else None


def _plain_mesh_paths(text: str) -> str:
    """``file://`` mesh URIs as plain paths (what Rerun's URDF loader opens)."""
    import re
    import urllib.parse

    return re.sub(
        r'(<mesh\b[^>]*\bfilename\s*=\s*")file://([^"]+)(")',
        lambda m: m.group(1) + urllib.parse.unquote(m.group(2)) + m.group(3),
        text,
    )


def joint_map(
    tree: Any, urdf_joint_names: str, joint_names: list[str], notes: list[str]
) -> list[tuple[int, Any]]:
    """(column of x, URDF joint) pairs: by the names the backend logged, else in URDF order."""
    n = len(joint_names)
    try:
        names = json.loads(urdf_joint_names or "null") or joint_names
    except ValueError:
        names = joint_names
    pairs = []
    for j, name in enumerate(names[:n]):
        joint = tree.get_joint_by_name(name)
        if joint is not None and joint.joint_type != "fixed":
            pairs.append((j, joint))
    if len(pairs) == n:
        return pairs
    movable = [jt for jt in tree.joints() if jt.joint_type in ("revolute", "continuous", "prismatic")]
    if len(movable) >= n:
        notes.append("joint names do not match the URDF; its first movable joints are used in order")
        return list(enumerate(movable[:n]))
    notes.append(f"the URDF has {len(movable)} movable joints, the log {n}; 3D arm not posed")
    return []


def send_robot(rec: Any, pairs: list[tuple[int, Any]], t: NDArray, k: NDArray, x: NDArray) -> list[str]:
    """The joint transforms of the ticks with a finite x; returns the entity paths."""
    import rerun as rr

    finite = np.isfinite(x).all(axis=1)
    if not finite.all():  # a diverged run's last tick: no transform from inf/NaN
        t, k, x = t[finite], k[finite], x[finite]
    if not len(x):
        return []
    index = [rr.TimeColumn(TIMELINE, duration=t), rr.TimeColumn("tick", sequence=k)]
    paths = []
    for j, joint in pairs:
        # clamp=False: show what the arm did, even past a limit the URDF states.
        cols = joint.compute_transform_columns(x[:, j].tolist(), clamp=False)
        path = f"/tf/{safe(joint.name)}"
        rec.send_columns(path, indexes=index, columns=cols)
        paths.append(path)
    return paths


EE_ENTITIES = (("ee_d", "desired", DESIRED), ("ee", "actual", ACTUAL))


def log_end_effector_static(rec: Any, frame: str | None, paths: Mapping[str, NDArray | None]) -> list[str]:
    """The end-effector styles (and, where given, its path as a line), once."""
    import rerun as rr

    out = []
    for key, label, color in EE_ENTITIES:
        base = f"/robot/end_effector/{label}"
        if frame:  # the positions are in the base frame, i.e. the URDF's root link
            rec.log(base, rr.CoordinateFrame(frame), static=True)
        rec.log(base, rr.Points3D.from_fields(colors=[color], radii=[0.012]), static=True)
        out.append(base)
        pts = paths.get(key)
        if pts is not None:
            ok = np.isfinite(pts).all(axis=1)
            if ok.any():
                if frame:
                    rec.log(f"{base}_path", rr.CoordinateFrame(frame), static=True)
                rec.log(
                    f"{base}_path", rr.LineStrips3D([pts[ok]], colors=[color], radii=[0.002]), static=True
                )
                out.append(f"{base}_path")
    return out


def send_end_effector(rec: Any, t: NDArray, k: NDArray, cols: Mapping[str, NDArray]) -> None:
    """The end effector over time (actual and desired), finite ticks only."""
    import rerun as rr

    for key, label, _color in EE_ENTITIES:
        pts = cols[key]
        ok = np.isfinite(pts).all(axis=1)
        if not ok.any():
            continue
        rec.send_columns(
            f"/robot/end_effector/{label}",
            indexes=[rr.TimeColumn(TIMELINE, duration=t[ok]), rr.TimeColumn("tick", sequence=k[ok])],
            columns=rr.Points3D.columns(positions=pts[ok]),
        )


__all__ = [
    "ACTUAL",
    "DESIRED",
    "JOINT_FIELDS",
    "OTHER",
    "SIGNAL_VIEWS",
    "TIMELINE",
    "Layout",
    "blueprint",
    "joint_entities",
    "joint_map",
    "load_tree_from_metadata",
    "load_urdf_tree",
    "log_end_effector_static",
    "log_styles",
    "safe",
    "send_end_effector",
    "send_robot",
    "send_signals",
]
