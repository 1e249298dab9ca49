"""The Foxglove-ready topics of a run log: the arm as Foxglove's 3D panel draws it.

Written into the run's own MCAP file through the writer's generic channel API
(``LogWriter.add_channel`` / ``write_raw``), in the file's ros2msg/CDR family
(topics and schemas: ``logs/schema.py``):

* ``/robot_description``: the URDF text, once at the start;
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
)
from ffotsmc_cli.viewer.urdf_kinematics import ArmKinematics, UrdfError, UrdfModel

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
    if not path:
        return None
    if not Path(path).is_file():
        raise UrdfError(f"URDF {path} not found")
    try:
        names = json.loads(meta.get("urdf_joint_names", "") or "null") or joint_names
        offset = json.loads(meta.get("end_effector_offset_m", "") or "null") or (0.0, 0.0, 0.0)
    except ValueError:
        names, offset = joint_names, (0.0, 0.0, 0.0)
    model = UrdfModel.from_file(path)
    return ArmKinematics(model, list(names), meta.get("end_effector_link") or None, tuple(offset))


class FoxgloveTopics:
    """Writes the topics of the module docstring into ``writer`` as a run goes."""

    def __init__(self, writer: Any, kin: ArmKinematics, every: int) -> None:
        self.writer, self.kin = writer, kin
        self.every = max(1, int(every))
        root = kin.model.root
        self._tf = TFMessageEncoder([(j.parent, j.child) for j in kin.driven])
        self._pt = PointStampedEncoder(root)
        t0 = writer.last_time_ns
        desc = writer.add_channel(ROBOT_DESCRIPTION_TOPIC, STRING_SCHEMA, STRING_MSGDEF)
        writer.write_raw(desc, t0, encode_string(description_text(kin.model)))
        static = kin.static_transforms()
        tf_static = writer.add_channel(TF_STATIC_TOPIC, TF_SCHEMA, TF_MSGDEF)
        enc = TFMessageEncoder([(p, c) for p, c, _t, _r in static])
        writer.write_raw(
            tf_static, t0, enc.encode(t0, [t for *_x, t, _r in static], [r for *_x, r in static])
        )
        self._tf_cid = writer.add_channel(TF_TOPIC, TF_SCHEMA, TF_MSGDEF)
        self._ee_cid = writer.add_channel(EE_ACTUAL_TOPIC, POINT_STAMPED_SCHEMA, POINT_STAMPED_MSGDEF)
        self._eed_cid = writer.add_channel(EE_DESIRED_TOPIC, POINT_STAMPED_SCHEMA, POINT_STAMPED_MSGDEF)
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
        w, ts = self.writer, self.writer.last_time_ns
        if not np.isfinite(x).all():  # a diverged tick has no pose
            return
        trans, rot = self.kin.joint_transforms(x)
        w.write_raw(self._tf_cid, ts, self._tf.encode(ts, trans, rot), k)
        w.write_raw(self._ee_cid, ts, self._pt.encode(ts, self.kin.end_effector(x) if ee is None else ee), k)
        w.write_raw(
            self._eed_cid, ts, self._pt.encode(ts, self.kin.end_effector(x_d) if ee_d is None else ee_d), k
        )
        self.messages += 3


__all__ = ["TF_RATE_HZ", "FoxgloveTopics", "description_text", "kinematics_from_metadata"]
