"""The robot's model file (a URDF, or an MJCF ``.xml`` for MuJoCo): what the config,
both engines and the viewers read from it, in one place.

* :func:`read_joints`: every joint's name, kind, limits and effort, to count and
  check the joints when a config is validated (a URDF by its XML; an MJCF model
  compiled by MuJoCo, whose defaults classes decide its limits).
* :func:`resolve_mesh`: a mesh file name as an absolute path. ``package://NAME/rest``
  (the ROS convention of most vendor URDFs) is looked up in the configured package
  folders first, then in the URDF's own folder and each folder above it: the first
  folder ``D`` with ``D/NAME/rest``, or named ``NAME`` with ``D/rest``, wins (the
  ROS package ``NAME`` is usually a folder of that name beside or above the URDF).
  ``file://`` URIs and relative names are taken as paths (relative to the URDF).
* :func:`prepared_urdf`: the URDF as the engines and the viewers load it: every
  mesh an absolute path (or ``file://`` URI), and each locked joint turned into a
  fixed joint at its locked position (its origin composed with the joint's motion).
  A joint held at one position is a fixed joint: the actuated joints' dynamics are
  exactly those of the arm with that joint welded (the locked joint's constraint
  force takes the rest), on either engine, with no stiffness to tune.

Errors are :class:`ModelError` (a ``ValueError`` with a one-line message); the
config turns them into its own one-line errors.
"""

from __future__ import annotations

import math
import urllib.parse
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

#: How a URDF joint type maps onto the kinds the plants choose from.
_URDF_KINDS = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic", "fixed": "fixed"}


class ModelError(ValueError):
    """A robot model that cannot be used (one line)."""


@dataclass(frozen=True)
class JointInfo:
    """One joint of the model: ``kind`` "revolute", "prismatic", "fixed" or "other";
    limits in rad or m (inf where there are none); ``effort`` the model's force or
    torque limit (None where it gives none); ``home`` the position the model is
    built at (0 in a URDF, the joint's ``ref`` in MJCF)."""

    name: str
    kind: str
    lower: float
    upper: float
    effort: float | None
    velocity: float | None
    home: float = 0.0

    @property
    def movable(self) -> bool:
        return self.kind != "fixed"

    def clip(self, q: float) -> float:
        return min(max(q, self.lower), self.upper)


def is_mjcf(path: str | Path) -> bool:
    """Whether the model file is MJCF (by its extension: ``.xml``; a URDF is ``.urdf``)."""
    return Path(path).suffix.lower() == ".xml"


def _parse(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ModelError(f"cannot load {path}: cannot read it as XML ({exc})") from None


def _float(text: str | None) -> float | None:
    try:
        return None if text is None else float(text)
    except ValueError:
        return None


def read_joints(path: str | Path) -> list[JointInfo]:
    """The joints of a URDF or MJCF file, in the file's (tree) order."""
    p = Path(path)
    if is_mjcf(p):
        return _mjcf_joints(p)
    root = _parse(p)
    if root.tag != "robot":
        raise ModelError(f"{p} is not a URDF (its root element is <{root.tag}>)")
    out = []
    for el in root.findall("joint"):
        typ = el.get("type", "fixed")
        kind = _URDF_KINDS.get(typ, "other")
        lim = el.find("limit")
        lo = _float(None if lim is None else lim.get("lower"))
        hi = _float(None if lim is None else lim.get("upper"))
        lower, upper = (lo or 0.0, hi or 0.0) if typ != "continuous" else (0.0, 0.0)
        if lower >= upper:  # continuous, or no limits given: none (as PyBullet reads it)
            lower, upper = -math.inf, math.inf
        effort = _float(None if lim is None else lim.get("effort"))
        velocity = _float(None if lim is None else lim.get("velocity"))
        out.append(
            JointInfo(
                el.get("name", ""),
                kind,
                lower,
                upper,
                effort if effort and effort > 0 else None,
                velocity if velocity and velocity > 0 else None,
            )
        )
    return out


def _mjcf_joints(path: Path) -> list[JointInfo]:
    import os
    import sys

    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "disable")  # as plants/mujoco.py: no renderer
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        raise ModelError(f"MuJoCo cannot load {path}: {' '.join(str(exc).split())}") from None
    kinds = {int(mujoco.mjtJoint.mjJNT_HINGE): "revolute", int(mujoco.mjtJoint.mjJNT_SLIDE): "prismatic"}
    out = []
    for j in range(m.njnt):
        limited = bool(m.jnt_limited[j])
        lo, hi = (float(m.jnt_range[j][0]), float(m.jnt_range[j][1])) if limited else (-math.inf, math.inf)
        effort = float(max(abs(m.jnt_actfrcrange[j][0]), abs(m.jnt_actfrcrange[j][1])))
        out.append(
            JointInfo(
                mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}",
                kinds.get(int(m.jnt_type[j]), "other"),
                lo,
                hi,
                effort if m.jnt_actfrclimited[j] and effort > 0 else None,
                None,
                float(m.qpos0[m.jnt_qposadr[j]]),
            )
        )
    return out


# --- meshes -----------------------------------------------------------------------------


def resolve_mesh(name: str, model_path: str | Path, package_path: Sequence[str | Path] = ()) -> Path | None:
    """The absolute path of a mesh file name of the model (module docstring), or None
    for a ``package://`` URI no folder provides or a URI of another scheme."""
    base = Path(model_path).resolve().parent
    if name.startswith("package://"):
        rest = name[len("package://") :]
        pkg, _, sub = rest.partition("/")
        for folder in [*(Path(d) for d in package_path), base, *base.parents]:
            for candidate in (folder / pkg / sub, folder / sub if folder.name == pkg else None):
                if candidate is not None and candidate.is_file():
                    return candidate.resolve()
        return None
    if name.startswith("file://"):
        return Path(urllib.parse.unquote(urllib.parse.urlparse(name).path))
    if "://" in name:
        return None
    return (base / name).resolve()


# --- rotations (plain floats: this is set-up, not a run's arithmetic) -------------------------


def _rpy_matrix(r: float, p: float, y: float) -> list[list[float]]:
    """R = Rz(y) Ry(p) Rx(r), the URDF's fixed-axis roll, pitch, yaw."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def _axis_matrix(a: Sequence[float], q: float) -> list[list[float]]:
    """Rotation by q about the unit axis a (Rodrigues)."""
    x, y, z = a
    c, s, t = math.cos(q), math.sin(q), 1.0 - math.cos(q)
    return [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]


def _mul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    return [[a[i][0] * b[0][k] + a[i][1] * b[1][k] + a[i][2] * b[2][k] for k in range(3)] for i in range(3)]


def _matrix_rpy(m: list[list[float]]) -> tuple[float, float, float]:
    sp = -m[2][0]
    pitch = math.asin(max(-1.0, min(1.0, sp)))
    if abs(sp) < 1.0 - 1e-12:
        return math.atan2(m[2][1], m[2][2]), pitch, math.atan2(m[1][0], m[0][0])
    return 0.0, pitch, math.atan2(-m[0][1], m[1][1])  # gimbal lock: roll folded into yaw


def _triple(text: str | None, default: tuple[float, float, float]) -> tuple[float, float, float]:
    if text is None:
        return default
    try:
        v = [float(s) for s in text.split()]
    except ValueError:
        raise ModelError(f"{text!r} is not three numbers") from None
    if len(v) != 3:
        raise ModelError(f"{text!r} is not three numbers")
    return v[0], v[1], v[2]


def _fix_joint(el: ET.Element, q: float) -> None:
    """Turn a URDF joint into a fixed one at position q (its child where q puts it)."""
    typ = el.get("type", "fixed")
    origin = el.find("origin")
    if origin is None:
        origin = ET.SubElement(el, "origin")
    xyz = _triple(origin.get("xyz"), (0.0, 0.0, 0.0))
    rpy = _triple(origin.get("rpy"), (0.0, 0.0, 0.0))
    ax_el = el.find("axis")
    a = _triple(None if ax_el is None else ax_el.get("xyz"), (1.0, 0.0, 0.0))
    norm = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2) or 1.0
    a = (a[0] / norm, a[1] / norm, a[2] / norm)
    r0 = _rpy_matrix(*rpy)
    if q != 0.0 and typ in ("revolute", "continuous"):
        rpy = _matrix_rpy(_mul(r0, _axis_matrix(a, q)))
    elif q != 0.0 and typ == "prismatic":
        xyz = tuple(xyz[i] + q * (r0[i][0] * a[0] + r0[i][1] * a[1] + r0[i][2] * a[2]) for i in range(3))
    origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
    origin.set("rpy", " ".join(repr(float(v)) for v in rpy))
    el.set("type", "fixed")
    for tag in ("axis", "limit", "dynamics", "mimic", "safety_controller", "calibration"):
        for child in el.findall(tag):
            el.remove(child)


def prepared_urdf(
    path: str | Path,
    locked: Mapping[str, float] | None = None,
    package_path: Sequence[str | Path] = (),
    *,
    uris: bool = False,
) -> ET.Element:
    """The URDF's root element with every mesh an absolute path (``file://`` URIs with
    ``uris``, for Foxglove) and each joint of ``locked`` fixed at its position.
    A mesh no folder provides is an error naming it and where it was looked for."""
    p = Path(path).resolve()
    root = _parse(p)
    if root.tag != "robot":
        raise ModelError(f"{p} is not a URDF (its root element is <{root.tag}>)")
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if not name:
            continue
        target = resolve_mesh(name, p, package_path)
        if target is None:
            where = ", ".join(str(d) for d in [*package_path, p.parent]) + " and the folders above it"
            raise ModelError(
                f"mesh {name} not found (looked in {where}); add its folder to plant.package_path"
            )
        mesh.set("filename", target.as_uri() if uris else str(target))
    locked = dict(locked or {})
    by_name = {el.get("name", ""): el for el in root.findall("joint")}
    for name, q in locked.items():
        if name not in by_name:
            raise ModelError(f"no joint {name!r} to lock in {p}")
        _fix_joint(by_name[name], float(q))
    return root


def prepared_urdf_text(
    path: str | Path,
    locked: Mapping[str, float] | None = None,
    package_path: Sequence[str | Path] = (),
    *,
    uris: bool = False,
) -> str:
    """:func:`prepared_urdf` as XML text."""
    return ET.tostring(prepared_urdf(path, locked, package_path, uris=uris), encoding="unicode")


__all__ = [
    "JointInfo",
    "ModelError",
    "is_mjcf",
    "prepared_urdf",
    "prepared_urdf_text",
    "read_joints",
    "resolve_mesh",
]
