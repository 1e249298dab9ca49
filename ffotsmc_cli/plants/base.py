"""Plants behind one small interface (see :class:`Backend`).

A backend knows only the plant: it reports the measured state, takes a torque,
and advances time. It never sees the controller, the log or the CLI. The loop
(``ffotsmc_cli.loop``) drives it as

    x, xdot = backend.measure()      # at t = k h
    ... controller ...
    backend.apply(tau)               # hold tau over [k h, (k+1) h), advance to (k+1) h

Optional capability: ``forward_kinematics(q)`` maps joint positions (N, n) to
end-effector positions (N, 3) in metres, base frame; ``end_effector()`` returns the
actual end-effector position now. A backend without them returns None from
``end_effector()`` and has no ``forward_kinematics`` attribute; logs of such runs
hold no Cartesian signals.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray


class BackendError(RuntimeError):
    """A plant could not be started or stopped working (one-line message)."""


class Backend(Protocol):
    #: Number of actuated joints.
    n_joints: int
    #: Joint names, length n_joints.
    joint_names: list[str]
    #: Per joint: True for revolute (rad; errors reported in degrees), False for
    #: prismatic (m; errors reported in mm).
    revolute: list[bool]
    #: Control period in seconds.
    h: float

    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Measured joint positions and velocities at the current instant."""
        ...

    def apply(self, tau: NDArray[np.float64]) -> None:
        """Hold ``tau`` (N m or N) over the next period and advance one period."""
        ...

    def end_effector(self) -> NDArray[np.float64] | None:
        """Actual end-effector position (m) in the base frame, or None if unknown."""
        ...

    def close(self) -> None:
        """Release the plant (idempotent)."""
        ...
