"""A run log as a table: every per-tick signal, one column per joint, units in the names.

``ffotsmc export LOG.mcap --format csv|mat``. The columns are those of the tick
message (``logs/schema.py``), in its order: ``k``, ``t_s``, then per joint
``<signal>_<joint>_<unit>`` (for example ``x_joint1_rad``, ``tau_joint1_Nm``),
``ee_x_m`` ... ``ee_d_z_m`` where the plant knows the end effector, the loop
timing (``period_s`` ...) and ``overrun``. Every name is a valid MATLAB identifier
of at most 63 characters, so ``.mat`` variables and CSV headers are the same.

Units follow the joint's kind (revolute / prismatic): positions rad / m,
velocities rad_s / m_s, accelerations (``xddot_d``, ``psi_hat``, which is an
acceleration by eq. (13)) rad_s2 / m_s2, torque Nm / N. Three signals of the
paper have no SI unit of their own, and their names say what they are scaled by:
``s`` of eq. (18) (``cD^alpha e``: rad_s_alpha), ``u`` of eq. (27) (the torque of
(14) is Mo eta u, so u is an acceleration divided by eta: rad_s2_per_eta), and
``x3_hat`` of eq. (16) (eta x^2 - psi^/eta: eta_rad_s).

CSV: one header row, then one row per tick, every value printed with 17
significant digits (``%.17g``), so a reader gets the logged float64 back exactly.
MAT: scipy's ``savemat`` (MATLAB 5 format; the paper's rig was MATLAB-based), as
MATLAB users index a signal: one N x n double per per-joint signal (``x``,
``tau``, ... ; column j is joint j, ``x(:, 3)``), N x 3 for ``ee`` and ``ee_d``
(x, y, z in m), N x 1 for ``k``, ``t_s``, the loop timing and ``overrun``;
``joints`` (the joint names in column order), ``units`` (a struct: signal ->
unit of each column, comma-separated where the joints' kinds differ),
``signals`` (the matrices' names in order) and ``ffotsmc``, a struct of the log's
metadata, end record and, for a damaged or truncated log, what is missing.

The output file is created exclusively (``open(..., "x")``): an existing file is
never replaced unless ``force``, and then through a temporary file renamed over
it, so a failed export leaves the old file as it was.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.logs.schema import EE_SIGNALS, TIMING_SIGNALS

FORMATS = ("csv", "mat")
#: MATLAB's longest variable name.
MAX_NAME = 63
#: Unit tag of each per-joint signal: (revolute, prismatic).
JOINT_UNITS: dict[str, tuple[str, str]] = {
    "x": ("rad", "m"),
    "xdot": ("rad_s", "m_s"),
    "x_d": ("rad", "m"),
    "xdot_d": ("rad_s", "m_s"),
    "xddot_d": ("rad_s2", "m_s2"),
    "e": ("rad", "m"),
    "s": ("rad_s_alpha", "m_s_alpha"),
    "u": ("rad_s2_per_eta", "m_s2_per_eta"),
    "tau": ("Nm", "N"),
    "x1_hat": ("rad", "m"),
    "x2_hat": ("rad_s", "m_s"),
    "x3_hat": ("eta_rad_s", "eta_m_s"),
    "psi_hat": ("rad_s2", "m_s2"),
    # the baselines' own signals (control/pid.py, control/adrc.py)
    "edot": ("rad_s", "m_s"),
    "integral": ("rad_s_time", "m_s_time"),
    "u0": ("rad_s2", "m_s2"),
    "z1": ("rad", "m"),
    "z2": ("rad_s", "m_s"),
    "z3": ("rad_s2", "m_s2"),
}


class ExportError(ValueError):
    """An export that cannot be made; the message is one line for the user."""


def _ident(text: str) -> str:
    """``text`` as a MATLAB identifier: letters, digits, underscores, a letter first."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return out if out[:1].isalpha() else f"j_{out}"


def columns(log: Any) -> list[tuple[str, NDArray[np.float64]]]:
    """(name, values) of every column of ``log`` (a :class:`~ffotsmc_cli.logs.RunLog`)."""
    d = log.data
    joints = [_ident(nm) for nm in log.joint_names]
    if len(set(joints)) != len(joints):
        joints = [f"joint{j + 1}" for j in range(len(joints))]
    revolute = log.revolute
    out: list[tuple[str, NDArray[np.float64]]] = [("k", d["k"]), ("t_s", d["t"])]
    for sig in log.joint_signals:
        for j, jn in enumerate(joints):
            # A plug-in controller's own signals carry no unit tag: their unit is its docs'.
            unit = JOINT_UNITS[sig][0 if revolute[j] else 1] if sig in JOINT_UNITS else ""
            out.append((f"{sig}_{jn}_{unit}".rstrip("_"), d[sig][:, j]))
    if log.has_ee:
        for sig in EE_SIGNALS:
            for i, axis in enumerate("xyz"):
                out.append((f"{sig}_{axis}_m", d[sig][:, i]))
    for sig in TIMING_SIGNALS:
        out.append((sig, d[sig]))
    out.append(("overrun", d["overrun"]))
    names = [n for n, _ in out]
    if len(set(names)) != len(names) or max(map(len, names)) > MAX_NAME:
        # Joint names long or alike enough to collide once shortened: number them.
        return columns(_Renamed(log))
    return out


class _Renamed:
    """A log whose joints are called joint1..jointN (see :func:`columns`)."""

    def __init__(self, log: Any) -> None:
        self._log = log
        self.joint_names = [f"joint{j + 1}" for j in range(len(log.joint_names))]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._log, name)


def completeness(log: Any) -> str:
    """One line on what of the run the log holds ("" when it is whole)."""
    parts = list(log.problems)
    if log.missing:
        ranges = ", ".join(f"{a}..{b - 1}" for a, b in log.missing[:5])
        more = f" and {len(log.missing) - 5} more ranges" if len(log.missing) > 5 else ""
        parts.append(f"missing ticks {ranges}{more}")
    return "; ".join(parts)


def _open_exclusive(path: Path, force: bool) -> tuple[Any, Path | None]:
    """A binary file to write; with ``force`` a temporary beside ``path`` (renamed later)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise ExportError(f"--out: cannot use {path}: {exc.strerror or exc}") from None
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise ExportError(f"--out: {path} is a directory")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise ExportError(f"--out: {path} is not a regular file (a device, FIFO or socket)")
    if st is not None and not force:
        raise ExportError(f"--out: {path} exists; give --force to replace it")
    try:
        if force:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fd, 0o666 & ~umask)  # as open() would create it, not mkstemp's 0600
            return os.fdopen(fd, "wb"), Path(tmp)
        return open(path, "xb"), None  # noqa: SIM115 - closed by export()
    except FileExistsError:
        raise ExportError(f"--out: {path} exists; give --force to replace it") from None
    except OSError as exc:
        raise ExportError(f"--out: cannot create {path}: {exc.strerror or exc}") from None


def _write_csv(fh: Any, cols: list[tuple[str, NDArray[np.float64]]]) -> None:
    table = np.column_stack([np.asarray(v, dtype=np.float64) for _, v in cols]) if cols[0][1].size else None
    fh.write((",".join(n for n, _ in cols) + "\n").encode())
    if table is not None:
        np.savetxt(fh, table, fmt="%.17g", delimiter=",")


#: Names of the MAT file's own variables, never those of a signal.
_MAT_OWN = ("joints", "units", "signals", "ffotsmc")


def matrices(log: Any) -> list[tuple[str, NDArray[np.float64], str]]:
    """(name, N x n matrix, unit of its columns) of every signal of ``log``, in the
    tick message's order: the MAT export's variables."""
    d = log.data
    revolute = log.revolute
    out: list[tuple[str, NDArray[np.float64], str]] = [("k", d["k"], ""), ("t_s", d["t"], "s")]
    for sig in log.joint_signals:
        units = [JOINT_UNITS[sig][0 if r else 1] for r in revolute] if sig in JOINT_UNITS else [""]
        out.append((sig, d[sig], units[0] if len(set(units)) == 1 else ", ".join(units)))
    if log.has_ee:
        out += [(sig, d[sig], "m") for sig in EE_SIGNALS]
    out += [(sig, d[sig], "s") for sig in TIMING_SIGNALS]
    out.append(("overrun", d["overrun"], ""))
    taken: set[str] = set(_MAT_OWN)
    named = []
    for name, values, unit in out:
        ident = _ident(name)[:MAX_NAME]
        while ident in taken:  # a plug-in signal called like another variable
            ident = f"s_{ident}"[:MAX_NAME]
        taken.add(ident)
        m = np.asarray(values, dtype=np.float64)
        named.append((ident, m.reshape(len(m), -1), unit))
    return named


def _write_mat(fh: Any, log: Any, note: str) -> None:
    from scipy.io import savemat

    info = {k: str(v) for k, v in log.meta.items() if _ident(k) == k}
    info.update({f"end_{k}": str(v) for k, v in (log.end or {}).items() if _ident(k) == k})
    info["status"] = log.status
    info["incomplete"] = note
    mats = matrices(log)
    mdict: dict[str, Any] = {name: m for name, m, _ in mats}
    mdict["joints"] = np.array(list(log.joint_names), dtype=object)
    mdict["units"] = {name: unit for name, _, unit in mats}
    mdict["signals"] = np.array([name for name, _, _ in mats], dtype=object)
    mdict["ffotsmc"] = info
    savemat(fh, mdict, do_compression=True, oned_as="column")


def export(log_path: str | Path, out: str | Path, fmt: str, *, force: bool = False) -> tuple[int, str]:
    """Write the log's ticks to ``out`` as ``fmt``; return (samples written, what is missing or "").

    Raises :class:`ExportError` (or the reader's ``LogError``) with one line.
    """
    from ffotsmc_cli.logs import read_log

    if fmt not in FORMATS:
        raise ExportError(f"--format: expected csv or mat, got {fmt!r}")
    log = read_log(log_path)
    cols = columns(log)
    note = completeness(log)
    path = Path(out)
    fh, tmp = _open_exclusive(path, force)
    try:
        with fh:
            if fmt == "csv":
                _write_csv(fh, cols)
            else:
                _write_mat(fh, log, note)
        if tmp is not None:
            os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp if tmp is not None else path)  # never leave half a file
        if isinstance(exc, OSError):
            raise ExportError(f"--out: cannot write {path}: {exc.strerror or exc}") from None
        raise
    return log.samples, note
