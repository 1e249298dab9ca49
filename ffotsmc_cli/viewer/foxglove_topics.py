"""The Foxglove-ready topics of a run log: the arm as Foxglove's 3D panel draws it.

Written into the run's own MCAP file through the writer's generic channel API
(``LogWriter.add_channel`` / ``write_raw``), in the file's ros2msg/CDR family
(topics and schemas: ``logs/schema.py``):

* ``/robot_description``: the URDF text, once at the start (the plant's
  ``robot_description`` metadata where it gives one: locked joints fixed,
  ``package://`` meshes resolved to ``file://`` URIs, an MJCF model as a URDF of
  its tree and primitive geoms);
* ``/tf_static``: once, the fixed joints and the end-effector frame;
* ``/tf``: every ``every``-th tick, the parent -> child transform of each
  driven joint at the measured x (``viewer/urdf_kinematics.py``);
* ``/end_effector/actual`` and ``/end_effector/desired`` at the same ticks: the
  logged end effector and its reference when the plant has them, else the
  URDF's forward kinematics of x and x_d.

Decimated because a full set of transforms costs several times a tick of the
writer (``benchmarks/bench_log.py`` measures both); 50 Hz is smooth on screen,
and the exact per-tick values stay in ``/ffotsmc/tick``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.logs.schema import (
    EE_ACTUAL_TOPIC,
    EE_DESIRED_TOPIC,
    POINT_STAMPED_MSGDEF,
    POINT_STAMPED_SCHEMA,
    ROBOT_DESCRIPTION_TOPIC,
    STRING_MSGDEF,
    STRING_SCHEMA,
    TF_MSGDEF,
    TF_SCHEMA,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    PointStampedEncoder,
    TFMessageEncoder,
    encode_string,
    scatter_tf,
)
from ffotsmc_cli.jit import all_finite, kernel, warm_up_with
from ffotsmc_cli.viewer.urdf_kinematics import ArmKinematics, UrdfError, UrdfModel, joint_rotations

#: Rate of /tf and the end-effector points in the log (Hz).
TF_RATE_HZ = 50.0

_MESH = re.compile(r'(<mesh\b[^>]*\bfilename\s*=\s*")([^"]+)(")')


def description_text(model: UrdfModel) -> str:
    """The URDF text for /robot_description: relative mesh paths as absolute ``file://``
    URIs (a viewer reading the log elsewhere cannot resolve them against the file)."""
    if model.path is None:
        return model.text
    base = model.path.parent

    def absolute(m: re.Match[str]) -> str:
        name = m.group(2)
        if "://" in name or name.startswith("/"):
            return m.group(0)
        return f"{m.group(1)}{(base / name).resolve().as_uri()}{m.group(3)}"

    return _MESH.sub(absolute, model.text)


def kinematics_from_metadata(meta: dict[str, str], joint_names: list[str]) -> ArmKinematics | None:
    """The arm's kinematics from a run's metadata (``urdf``, ``urdf_joint_names``,
    ``end_effector_link``, ``end_effector_offset_m``: what a plant's ``log_metadata``
    gives), or None when the plant names no URDF. A URDF that cannot be used
    raises :class:`UrdfError` (one line)."""
    path = meta.get("urdf", "")
    description = meta.get("robot_description", "")
    if not path and not description:
        return None
    if not description and not Path(path).is_file():
        raise UrdfError(f"URDF {path} not found")
    try:
        names = json.loads(meta.get("urdf_joint_names", "") or "null") or joint_names
        offset = json.loads(meta.get("end_effector_offset_m", "") or "null") or (0.0, 0.0, 0.0)
    except ValueError:
        names, offset = joint_names, (0.0, 0.0, 0.0)
    # The plant's own description: locked joints fixed where they are held, meshes as
    # file URIs (package:// resolved), an MJCF model's tree; else the file itself.
    model = UrdfModel.from_string(description) if description else UrdfModel.from_file(path)
    return ArmKinematics(model, list(names), meta.get("end_effector_link") or None, tuple(offset))


#: The arm's topics: (topic, schema name, ros2msg text), in the order of ArmMessages.
ARM_TOPICS = (
    (ROBOT_DESCRIPTION_TOPIC, STRING_SCHEMA, STRING_MSGDEF),
    (TF_STATIC_TOPIC, TF_SCHEMA, TF_MSGDEF),
    (TF_TOPIC, TF_SCHEMA, TF_MSGDEF),
    (EE_ACTUAL_TOPIC, POINT_STAMPED_SCHEMA, POINT_STAMPED_MSGDEF),
    (EE_DESIRED_TOPIC, POINT_STAMPED_SCHEMA, POINT_STAMPED_MSGDEF),
)


@kernel
def _fill_arm_messages(
    x: NDArray[np.float64],
    ee: NDArray[np.float64],
    ee_d: NDArray[np.float64],
    a0: NDArray[np.float64],
    a1: NDArray[np.float64],
    xyz: NDArray[np.float64],
    tf_f64: NDArray[np.float64],
    vidx: NDArray[np.intp],
    tf_u32: NDArray[np.uint32],
    sidx: NDArray[np.intp],
    actual: tuple,
    desired: tuple,
    sec: int,
    nsec: int,
) -> bool:
    """The three messages of a tick of a revolute arm in their templates, in one call:
    each joint's transform (ArmKinematics.joint_transforms) and stamp
    (TFMessageEncoder.encode), the two end-effector points (PointStampedEncoder.encode).
    False, with nothing written, where x, ee or ee_d is not finite (the caller's
    Python path handles those)."""
    if x.shape[0] != a0.shape[0] or ee.shape[0] != 3 or ee_d.shape[0] != 3:
        raise ValueError("arm messages: one position per driven joint and 3-D end effectors")
    for v in (x, ee, ee_d):
        for i in range(v.shape[0]):
            if not math.isfinite(v[i]):
                return False
    n = x.shape[0]
    values = np.empty((n, 7))  # translation, rotation: what TFMessageEncoder.encode scatters
    values[:, :3] = xyz
    rotation = np.empty((n, 4))
    joint_rotations(0.5 * x, a0, a1, rotation)
    values[:, 3:] = rotation
    scatter_tf(tf_f64, vidx, values, tf_u32, sidx, sec, nsec)
    for (stamp, point), p in ((actual, ee), (desired, ee_d)):
        stamp[0], stamp[1] = sec, nsec
        for m in range(3):
            point[m] = p[m]
    return True


@kernel
def _fill_arm_block(
    xs: NDArray[np.float64],
    ees: NDArray[np.float64],
    ee_ds: NDArray[np.float64],
    secs: NDArray[np.int64],
    nsecs: NDArray[np.int64],
    fast: tuple,
    templates: tuple,
    out: tuple,
    ok: NDArray[np.bool_],
) -> None:
    """:func:`_fill_arm_messages` for each row j of ``xs``, ``ees``, ``ee_ds`` at stamp
    (``secs[j]``, ``nsecs[j]``), each tick's three messages copied from ``templates``
    (the bytes the fill wrote) into row j of the three arrays of ``out``; ``ok[j]``
    False where the fill wrote nothing (not finite)."""
    a0, a1, xyz, tf_f64, vidx, tf_u32, sidx, actual, desired = fast
    for j in range(xs.shape[0]):
        ok[j] = _fill_arm_messages(
            xs[j], ees[j], ee_ds[j], a0, a1, xyz, tf_f64, vidx, tf_u32, sidx, actual, desired, secs[j],
            nsecs[j],
        )  # fmt: skip
        if ok[j]:
            out[0][j] = templates[0]
            out[1][j] = templates[1]
            out[2][j] = templates[2]


class ArmMessages:
    """The CDR messages of :data:`ARM_TOPICS` for one arm: what the log writes and the
    live Foxglove server (``foxglove_live.py``) sends, from the same encoders."""

    def __init__(self, kin: ArmKinematics) -> None:
        self.kin = kin
        self._tf = TFMessageEncoder([(j.parent, j.child) for j in kin.driven])
        self._pt = PointStampedEncoder(kin.model.root)
        # The compiled path of tick (_fill_arm_messages): its own templates of the two
        # points, for a revolute arm.
        parts = kin.revolute_parts()
        self._pa, self._pd = PointStampedEncoder(kin.model.root), PointStampedEncoder(kin.model.root)
        points = (self._pa.views(), self._pd.views())
        self._fast = None if parts is None else (*parts, *self._tf.slots(), *points)
        #: The three templates as bytes, for the block of ticks (:meth:`ticks`).
        buffers = (self._tf.buffer, self._pa.buffer, self._pd.buffer)
        self._templates = tuple(np.frombuffer(b, dtype=np.uint8) for b in buffers)
        static = kin.static_transforms()
        self._static = TFMessageEncoder([(p, c) for p, c, _t, _r in static])
        self._static_t = [t for *_x, t, _r in static]
        self._static_r = [r for *_x, r in static]
        #: /robot_description's one message.
        self.description = encode_string(description_text(kin.model))

    def tf_static(self, stamp_ns: int) -> bytes:
        return self._static.encode(stamp_ns, self._static_t, self._static_r)

    def tick(
        self,
        stamp_ns: int,
        x: NDArray[np.float64],
        x_d: NDArray[np.float64],
        ee: NDArray[np.float64] | None,
        ee_d: NDArray[np.float64] | None,
    ) -> tuple[bytes, bytes, bytes] | None:
        """/tf, /end_effector/actual and /end_effector/desired at ``x`` (None if x is not
        finite: a diverged tick has no pose). An end effector that is None or not finite
        is the URDF's forward kinematics of x (x_d)."""
        if self._fast is not None and ee is not None and ee_d is not None:
            sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
            if _fill_arm_messages(x, ee, ee_d, *self._fast, sec & 0xFFFFFFFF, nsec):
                return bytes(self._tf.buffer), bytes(self._pa.buffer), bytes(self._pd.buffer)
        if not all_finite(x):
            return None
        kin, pt = self.kin, self._pt
        trans, rot = kin.joint_transforms(x)
        if ee is None or not all_finite(ee):
            ee = kin.end_effector(x)
        if ee_d is None or not all_finite(ee_d):
            ee_d = kin.end_effector(x_d)
        return self._tf.encode(stamp_ns, trans, rot), pt.encode(stamp_ns, ee), pt.encode(stamp_ns, ee_d)

    def ticks(
        self,
        stamps_ns: NDArray[np.int64],
        xs: NDArray[np.float64],
        x_ds: NDArray[np.float64],
        ees: NDArray[np.float64] | None,
        ee_ds: NDArray[np.float64] | None,
    ) -> list[tuple[Any, Any, Any] | None]:
        """:meth:`tick` of each row (stamp, x, x_d, ee, ee_d), the same bytes, the compiled
        fills of a whole block in one call (a lock-step batch's log, ``run/batch.py``)."""
        m = len(stamps_ns)
        if self._fast is None or ees is None or ee_ds is None or m == 0:
            return [self.tick(int(stamps_ns[j]), xs[j], x_ds[j], None if ees is None else ees[j],
                              None if ee_ds is None else ee_ds[j]) for j in range(m)]  # fmt: skip
        secs, nsecs = np.divmod(stamps_ns, 1_000_000_000)
        out = tuple(np.empty((m, len(t)), dtype=np.uint8) for t in self._templates)
        ok = np.zeros(m, dtype=np.bool_)
        fast = self._fast
        _fill_arm_block(
            np.ascontiguousarray(xs), np.ascontiguousarray(ees), np.ascontiguousarray(ee_ds),
            secs & 0xFFFFFFFF, nsecs, fast, self._templates, out, ok,
        )  # fmt: skip
        tf, pa, pd = out
        return [
            (tf[j].data, pa[j].data, pd[j].data) if ok[j]
            else self.tick(int(stamps_ns[j]), xs[j], x_ds[j], ees[j], ee_ds[j])
            for j in range(m)
        ]  # fmt: skip


@warm_up_with
def _warm_up() -> None:
    tf, pa, pd = TFMessageEncoder([("a", "b")]), PointStampedEncoder("a"), PointStampedEncoder("a")
    one, z3, points = np.ones((1, 4)), np.zeros(3), (pa.views(), pd.views())
    _fill_arm_messages(np.zeros(1), z3, z3.copy(), one, one, np.zeros((1, 3)), *tf.slots(), *points, 1, 2)
    templates = tuple(np.frombuffer(b, dtype=np.uint8) for b in (tf.buffer, pa.buffer, pd.buffer))
    out = tuple(np.empty((1, len(t)), dtype=np.uint8) for t in templates)
    z = np.zeros((1, 3))
    _fill_arm_block(
        np.zeros((1, 1)), z, z.copy(), np.ones(1, np.int64), np.ones(1, np.int64),
        (one, one, np.zeros((1, 3)), *tf.slots(), *points), templates, out, np.zeros(1, np.bool_),
    )  # fmt: skip


class FoxgloveTopics:
    """Writes :data:`ARM_TOPICS` into ``writer`` as a run goes (module docstring)."""

    def __init__(self, writer: Any, kin: ArmKinematics, every: int) -> None:
        self.writer = writer
        self.every = max(1, int(every))
        self.arm = ArmMessages(kin)
        desc, static, *self._cids = [writer.add_channel(t, name, text) for t, name, text in ARM_TOPICS]
        t0 = writer.last_time_ns
        writer.write_raw(desc, t0, self.arm.description)
        writer.write_raw(static, t0, self.arm.tf_static(t0))
        self.messages = 0

    def tick(
        self,
        k: int,
        x: NDArray[np.float64],
        x_d: NDArray[np.float64],
        ee: NDArray[np.float64] | None,
        ee_d: NDArray[np.float64] | None,
    ) -> None:
        """After the writer wrote tick ``k``: its transforms, every ``every``-th tick."""
        if k % self.every:
            return
        ts = self.writer.last_time_ns
        self.write(k, ts, self.arm.tick(ts, x, x_d, ee, ee_d))

    def write(self, k: int, stamp_ns: int, msgs: tuple[Any, Any, Any] | None) -> None:
        """Tick ``k``'s messages (:meth:`ArmMessages.tick`, or one of :meth:`ArmMessages.ticks`)
        at its log time, right after its record; nothing where there are none."""
        if msgs is None:
            return
        self.writer.write_raws(self._cids, stamp_ns, msgs, k)
        self.messages += 3


__all__ = [
    "ARM_TOPICS",
    "TF_RATE_HZ",
    "ArmMessages",
    "FoxgloveTopics",
    "description_text",
    "kinematics_from_metadata",
]
