"""Trajectory files: waypoint TOML and CSV, read and checked into the trajectories of
``control/trajectory.py``.

Waypoint files (``[trajectory] type = "waypoints"``)
----------------------------------------------------
A TOML file of joint-space waypoints::

    description = "what the motion is"
    units = "deg"                    # "deg" or "rad": positions, velocities, limits

    [limits]                         # required: the robot's joint limits
    position_min = [-170, -120, ...] # one per joint (or one number for all)
    position_max = [170, 120, ...]
    velocity_max = [85, 85, ...]     # units/s
    acceleration_max = [...]         # optional, units/s^2

    [[waypoint]]
    name = "home"                    # optional, used in messages
    time_s = 0.0                     # arrival time; the first waypoint is at 0
    position = [0, 30, 0, -60, 0, 90, 0]
    dwell_s = 1.5                    # optional: stay this long after arriving

    [[waypoint]]
    name = "pass"
    time_s = 3.0
    position = [...]
    via = true                       # optional: pass through without stopping
    velocity = [...]                 # optional for a via point (units/s)

Between consecutive waypoints the motion is a quintic polynomial per joint
with position, velocity and acceleration given at both ends, so x_d, xdot_d and
xddot_d are continuous everywhere (C2). A waypoint is a rest point (velocity and
acceleration zero) unless it is marked ``via``; a via point keeps acceleration
zero and, unless ``velocity`` is given, takes the velocity of the PCHIP rule
(harmonic mean of the adjacent mean slopes, zero where they change sign), which
keeps each move free of overshoot in practice. A dwell holds the position.
The trajectory lasts until the last waypoint's arrival plus its dwell.

Limits are taken from the file itself (the file is written for one robot), not
from the URDF: the waypoints, and the interpolated motion sampled densely on
every move, are checked against position, velocity (and acceleration, if
given) limits on load; a violation is one line naming the file, the waypoint,
the joint and the value. ``tests/test_configs.py`` checks that the shipped
files' limits lie inside the URDF's.

CSV files (``[trajectory] type = "csv"``)
-----------------------------------------
For users with their own planner: a header row, then one row per sample::

    t,x1,x2,...,xn[,v1,...,vn][,a1,...,an]

``t`` (s, from 0, increasing) is optional when the config gives
``sample_time_s``; ``x`` are positions, ``v``/``a`` optional velocities and
accelerations (all n or none), in the config's ``units``. Lines starting with
``#`` are comments. Missing derivatives are computed by second-order central
differences (``numpy.gradient``). At the file's sample instants the trajectory
returns the rows exactly; between them it interpolates linearly. A file of N
rows spaced dt lasts N dt (the last row holds for its own period).
"""

from __future__ import annotations

import csv
import math
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from ffotsmc_cli.config.trajectory import Waypoint, WaypointFile
from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.control.trajectory import (
    PiecewiseQuintic,
    SampledTrajectory,
    Trajectory,
    combine,
    quintic_coefficients,
)

if TYPE_CHECKING:
    from ffotsmc_cli.config.trajectory import LimitsConfig


# --- waypoint files ------------------------------------------------------------------


def _per_joint(value: list[float], n: int, where: str) -> NDArray[np.float64]:
    if len(value) == 1:
        return np.full(n, float(value[0]))
    if len(value) != n:
        raise ConfigError(f"{where}: expected 1 or {n} values (one per joint), got {len(value)}: {value}")
    return np.asarray(value, dtype=np.float64)


def _wp_label(i: int, wp: Waypoint) -> str:
    return f"waypoint {i + 1}" + (f" ({wp.name!r})" if wp.name else "")


def _pchip_velocity(m_prev: NDArray[np.float64], m_next: NDArray[np.float64]) -> NDArray[np.float64]:
    """Velocity at a via point: harmonic mean of the adjacent mean slopes, zero
    where they differ in sign (the PCHIP rule, Fritsch & Carlson)."""
    same = m_prev * m_next > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        hm = 2.0 / (1.0 / m_prev + 1.0 / m_next)
    return np.where(same, hm, 0.0)


def load_waypoints(path: str | Path, n_joints: int, time_scale: float = 1.0) -> PiecewiseQuintic:
    """Read and check a waypoint file (format in the module docstring).

    Raises :class:`ConfigError` (one line naming the file, the waypoint and the value).
    """
    from ffotsmc_cli.config import format_validation_error

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: trajectory file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read trajectory: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    try:
        f = WaypointFile.model_validate(data)
    except ValidationError as exc:
        msg = format_validation_error(exc, data)
        # pydantic counts list items from 0; the file's reader counts waypoints from 1.
        msg = _renumber_waypoint(msg)
        raise ConfigError(f"{p}: {msg}") from None
    n = n_joints
    scale = math.pi / 180.0 if f.units == "deg" else 1.0
    u = f.units
    lim = f.limits
    lo = _per_joint(lim.position_min, n, f"{p}: limits.position_min")
    hi = _per_joint(lim.position_max, n, f"{p}: limits.position_max")
    vmax = _per_joint(lim.velocity_max, n, f"{p}: limits.velocity_max")
    amax = (
        None
        if lim.acceleration_max is None
        else _per_joint(lim.acceleration_max, n, f"{p}: limits.acceleration_max")
    )
    if np.any(lo >= hi):
        j = int(np.argmax(lo >= hi))
        raise ConfigError(
            f"{p}: limits: joint {j + 1} position_min {lo[j]:g} is not below position_max {hi[j]:g}"
        )
    for name, arr in (("velocity_max", vmax), ("acceleration_max", amax)):
        if arr is not None and np.any(arr <= 0):
            raise ConfigError(f"{p}: limits.{name}: must be > 0, got {arr.tolist()}")

    wps = f.waypoint
    pos = []
    for i, wp in enumerate(wps):
        where = f"{p}: {_wp_label(i, wp)}"
        if len(wp.position) != n:
            raise ConfigError(
                f"{where}: position: expected {n} values (one per joint), "
                f"got {len(wp.position)}: {wp.position}"
            )
        q = np.asarray(wp.position, dtype=np.float64)
        out = (q < lo) | (q > hi)
        if out.any():
            j = int(np.argmax(out))
            raise ConfigError(
                f"{where}: joint {j + 1} position {q[j]:g} {u} is outside the limits "
                f"[{lo[j]:g}, {hi[j]:g}] {u}"
            )
        if wp.via and wp.dwell_s > 0:
            raise ConfigError(
                f"{where}: a via point passes through without stopping; dwell_s must be 0, got {wp.dwell_s:g}"
            )
        if wp.velocity is not None and not wp.via:
            raise ConfigError(
                f"{where}: velocity is only for via points (set via = true), it is a rest point"
            )
        if i == 0 and wp.time_s != 0:
            raise ConfigError(f"{where}: the first waypoint must be at time_s = 0, got {wp.time_s:g}")
        if i > 0:
            prev = wps[i - 1]
            leave = prev.time_s + prev.dwell_s
            if not wp.time_s > leave:
                raise ConfigError(
                    f"{where}: time_s {wp.time_s:g} s must be after {_wp_label(i - 1, prev)} is left "
                    f"(time_s + dwell_s = {leave:g} s)"
                )
        if (i == 0 or i == len(wps) - 1) and wp.via:
            raise ConfigError(f"{where}: the first and the last waypoint must be rest points (via = false)")
        pos.append(q)

    # Times in seconds (scaled), positions in file units until the end.
    arrive = [wp.time_s * time_scale for wp in wps]
    leave = [(wp.time_s + wp.dwell_s) * time_scale for wp in wps]
    vel = [np.zeros(n) for _ in wps]
    for i in range(1, len(wps) - 1):
        wp = wps[i]
        if not wp.via:
            continue
        if wp.velocity is not None:
            vel[i] = _per_joint(wp.velocity, n, f"{p}: {_wp_label(i, wp)}: velocity")
        else:
            m_prev = (pos[i] - pos[i - 1]) / (arrive[i] - leave[i - 1])
            m_next = (pos[i + 1] - pos[i]) / (arrive[i + 1] - leave[i])
            vel[i] = _pchip_velocity(m_prev, m_next)
        over = np.abs(vel[i]) > vmax
        if over.any():
            j = int(np.argmax(over))
            raise ConfigError(
                f"{p}: {_wp_label(i, wp)}: joint {j + 1} velocity {vel[i][j]:.4g} {u}/s exceeds "
                f"velocity_max {vmax[j]:g} {u}/s"
            )

    zero = np.zeros(n)
    starts: list[float] = []
    coeffs: list[NDArray[np.float64]] = []
    for i in range(len(wps)):
        if i > 0:
            T = arrive[i] - leave[i - 1]
            c = quintic_coefficients(pos[i - 1], vel[i - 1], zero, pos[i], vel[i], zero, T)
            _check_move(
                c, T, lo, hi, vmax, amax, f"{p}: {_wp_label(i, wps[i])}", _wp_label(i - 1, wps[i - 1]), u
            )
            starts.append(leave[i - 1])
            coeffs.append(c)
        if leave[i] > arrive[i] or i == len(wps) - 1:
            hold = np.zeros((6, n))
            hold[0] = pos[i]
            starts.append(arrive[i])
            coeffs.append(hold)
    duration = leave[-1]
    if duration <= arrive[-1]:
        # No final dwell: the last piece is a zero-length hold; drop it.
        starts.pop()
        coeffs.pop()
    C = np.stack(coeffs) * scale
    return PiecewiseQuintic(starts, C, duration)


def _renumber_waypoint(msg: str) -> str:
    import re

    return re.sub(r"\bwaypoint(?:\.|\[)(\d+)\]?", lambda m: f"waypoint[{int(m.group(1)) + 1}]", msg)


def _check_move(
    c: NDArray[np.float64],
    T: float,
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    vmax: NDArray[np.float64],
    amax: NDArray[np.float64] | None,
    where: str,
    prev: str,
    u: str,
) -> None:
    """Check one quintic move on a dense grid (401 points over its duration)."""
    tau = np.linspace(0.0, T, 401)
    powers = np.empty((401, 6))  # tau^i by products (not np.power, whose SIMD form varies by CPU)
    powers[:, 0] = 1.0
    for i in range(1, 6):
        powers[:, i] = powers[:, i - 1] * tau
    p = combine(powers.T[:, :, None], c[:, None, :])
    dp = combine((powers[:, :5] * np.arange(1, 6)).T[:, :, None], c[1:, None, :])
    ddp = combine((powers[:, :4] * np.array([2.0, 6.0, 12.0, 20.0])).T[:, :, None], c[2:, None, :])
    tol = 1e-9
    for j in range(c.shape[1]):
        pj = p[:, j]
        if pj.max() > hi[j] + tol or pj.min() < lo[j] - tol:
            worst = pj.max() if pj.max() > hi[j] + tol else pj.min()
            raise ConfigError(
                f"{where}: on the move from {prev}, joint {j + 1} position reaches {worst:.4g} {u}, outside "
                f"the limits [{lo[j]:g}, {hi[j]:g}] {u}"
            )
        peak = float(np.abs(dp[:, j]).max())
        if peak > vmax[j] * (1 + tol):
            raise ConfigError(
                f"{where}: on the move from {prev}, joint {j + 1} velocity reaches {peak:.4g} {u}/s "
                f"and exceeds velocity_max {vmax[j]:g} {u}/s (make the move longer)"
            )
        if amax is not None:
            peak = float(np.abs(ddp[:, j]).max())
            if peak > amax[j] * (1 + tol):
                raise ConfigError(
                    f"{where}: on the move from {prev}, joint {j + 1} acceleration reaches {peak:.4g} "
                    f"{u}/s^2 and exceeds acceleration_max {amax[j]:g} {u}/s^2 (make the move longer)"
                )


#: Longest time a CSV trajectory may span (s): about 11 days, far beyond any run a
#: machine can hold at a millisecond's sample time.
MAX_CSV_SPAN_S = 1e6


def load_csv(
    path: str | Path,
    n_joints: int,
    units: str = "rad",
    sample_time_s: float | None = None,
    limits: LimitsConfig | None = None,
) -> SampledTrajectory:
    """Read and check a CSV trajectory (format in the module docstring)."""
    p = Path(path)
    n = n_joints
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: trajectory file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read trajectory: {exc}") from None
    lines = [
        (i + 1, ln)
        for i, ln in enumerate(text.splitlines())
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not lines:
        raise ConfigError(f"{p}: empty CSV file (a header row and at least one sample are needed)")
    header_no, header_line = lines[0]
    header = [h.strip() for h in next(csv.reader([header_line]))]
    xs = [f"x{j + 1}" for j in range(n)]
    vs = [f"v{j + 1}" for j in range(n)]
    as_ = [f"a{j + 1}" for j in range(n)]
    known = {"t", *xs, *vs, *as_}
    unknown = [h for h in header if h not in known]
    if unknown:
        raise ConfigError(
            f"{p}:{header_no}: unknown column {unknown[0]!r}; expected t, x1..x{n}, "
            f"optionally v1..v{n}, a1..a{n}"
        )
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ConfigError(f"{p}:{header_no}: repeated column {dup[0]!r}")
    missing = [h for h in xs if h not in header]
    if missing:
        raise ConfigError(f"{p}:{header_no}: missing position column {missing[0]!r} (need x1..x{n})")
    for group, label in ((vs, "velocity"), (as_, "acceleration")):
        present = [h for h in group if h in header]
        if present and len(present) != n:
            absent = [h for h in group if h not in header]
            raise ConfigError(
                f"{p}:{header_no}: {label} columns must be all present or all absent; missing {absent[0]!r}"
            )
    col = {h: i for i, h in enumerate(header)}
    rows = np.empty((len(lines) - 1, len(header)))
    for r, (line_no, line) in enumerate(lines[1:]):
        cells = next(csv.reader([line]))
        if len(cells) != len(header):
            raise ConfigError(f"{p}:{line_no}: expected {len(header)} values, got {len(cells)}")
        for c, cell in enumerate(cells):
            try:
                v = float(cell)
            except ValueError:
                raise ConfigError(
                    f"{p}:{line_no}: column {header[c]!r}: not a number: {cell.strip()!r}"
                ) from None
            if not math.isfinite(v):
                raise ConfigError(
                    f"{p}:{line_no}: column {header[c]!r}: not a finite number: {cell.strip()!r}"
                )
            rows[r, c] = v
    if rows.shape[0] < 2:
        raise ConfigError(f"{p}: at least two samples are needed, got {rows.shape[0]}")
    data_lines = [ln for ln, _ in lines[1:]]
    if "t" in col:
        t = rows[:, col["t"]]
        if abs(t[0]) > 1e-12:
            raise ConfigError(f"{p}:{data_lines[0]}: t must start at 0, got {t[0]:g}")
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.argmax(dt <= 0)) + 1
            raise ConfigError(f"{p}:{data_lines[k]}: t must increase, got {t[k]:g} after {t[k - 1]:g}")
    else:
        if sample_time_s is None:
            raise ConfigError(
                f"{p}: no 't' column; set trajectory.sample_time_s to the file's sample spacing"
            )
        t = np.arange(rows.shape[0]) * sample_time_s
    if not t[-1] <= MAX_CSV_SPAN_S:  # a gap of 1e300 s: no run could follow it
        raise ConfigError(f"{p}: the samples span {t[-1]:g} s; at most {MAX_CSV_SPAN_S:g} s")
    scale = math.pi / 180.0 if units == "deg" else 1.0
    x = rows[:, [col[h] for h in xs]]
    if vs[0] in col:
        v = rows[:, [col[h] for h in vs]]
    else:
        v = np.gradient(x, t, axis=0, edge_order=2) if t.size > 2 else np.gradient(x, t, axis=0)
    if as_[0] in col:
        a = rows[:, [col[h] for h in as_]]
    else:
        a = np.gradient(v, t, axis=0, edge_order=2) if t.size > 2 else np.gradient(v, t, axis=0)
    for what, d in (("velocity", v), ("acceleration", a)):
        if not np.isfinite(d).all():
            k = int(np.argmax(~np.isfinite(d).all(axis=1)))
            raise ConfigError(f"{p}:{data_lines[k]}: the {what} there is not finite (samples too close in t)")
    if limits is not None:
        _check_samples(p, data_lines, x, v, a, limits, n, units)
    return SampledTrajectory(t, x * scale, v * scale, a * scale)


def _check_samples(p: Path, line_nos: list[int], x, v, a, limits: LimitsConfig, n: int, u: str) -> None:
    lo = _per_joint(limits.position_min, n, f"{p}: trajectory.limits.position_min")
    hi = _per_joint(limits.position_max, n, f"{p}: trajectory.limits.position_max")
    vmax = _per_joint(limits.velocity_max, n, f"{p}: trajectory.limits.velocity_max")
    checks = [
        ("position", x, (x < lo) | (x > hi), lambda j: f"the limits [{lo[j]:g}, {hi[j]:g}] {u}", u),
        ("velocity", v, np.abs(v) > vmax, lambda j: f"velocity_max {vmax[j]:g} {u}/s", f"{u}/s"),
    ]
    if limits.acceleration_max is not None:
        amax = _per_joint(limits.acceleration_max, n, f"{p}: trajectory.limits.acceleration_max")
        checks.append(
            (
                "acceleration",
                a,
                np.abs(a) > amax,
                lambda j: f"acceleration_max {amax[j]:g} {u}/s^2",
                f"{u}/s^2",
            )
        )
    for what, val, bad, lim_txt, unit in checks:
        if bad.any():
            k, j = np.argwhere(bad)[0]
            raise ConfigError(
                f"{p}:{line_nos[k]}: joint {j + 1} {what} {val[k, j]:.6g} {unit} is outside {lim_txt(j)}"
            )


# --- from a config -------------------------------------------------------------------


def from_config(cfg: Any, n_joints: int) -> Trajectory:
    """A waypoint or CSV trajectory from its validated config section."""
    from ffotsmc_cli.config.trajectory import CsvTrajectoryConfig, WaypointTrajectoryConfig

    if isinstance(cfg, WaypointTrajectoryConfig):
        return load_waypoints(cfg.file, n_joints, cfg.time_scale)
    if isinstance(cfg, CsvTrajectoryConfig):
        return load_csv(cfg.file, n_joints, cfg.units, cfg.sample_time_s, cfg.limits)
    raise ConfigError(f"trajectory.type: {getattr(cfg, 'type', cfg)!r} is not a file trajectory")
