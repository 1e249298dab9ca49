"""What keeps a wall-clock plant safe that does not depend on the plant: limits and the stop.

* :func:`check_reference`: every sample of the reference inside ``[plant.safety]``,
  before the bus is even opened;
* :func:`stop_sequence`: the orderly stop that ends every wall-clock run, whatever
  ended it (see ``run/realtime.py``).
"""

from __future__ import annotations

import math
import time
from contextlib import suppress
from dataclasses import dataclass
from typing import Any

import numpy as np

import ffotsmc_cli.config as C
from ffotsmc_cli.plants.base import WallClockPlant


def check_reference(
    plant: Any, ref_x: np.ndarray, ref_v: np.ndarray, h: float, label: str = "trajectory"
) -> None:
    """Every sample of the reference inside ``[plant.safety]``, before the arm moves.

    x_d within [position_min, position_max] and |xdot_d| strictly below
    velocity_limit, per joint and sample; otherwise a one-line ConfigError naming
    the joint, the first offending sample's time and value, and the limit.
    """
    s = plant.safety
    names = plant.joint_names
    pmin = np.array(plant.per_joint(s.position_min))
    pmax = np.array(plant.per_joint(s.position_max))
    vl = np.array(plant.per_joint(s.velocity_limit))
    bad = ~((ref_x >= pmin) & (ref_x <= pmax))  # NaN is outside too
    if bad.any():
        k, j = (int(i) for i in np.argwhere(bad)[0])
        raise C.ConfigError(
            f"{label}: {names[j]} is at {ref_x[k, j]:.6g} rad at t = {k * h:.3f} s, outside "
            f"plant.safety.position_min/position_max[{j}] = [{pmin[j]:g}, {pmax[j]:g}]; "
            "the run would stop there"
        )
    bad = ~(np.abs(ref_v) < vl)
    if bad.any():
        k, j = (int(i) for i in np.argwhere(bad)[0])
        raise C.ConfigError(
            f"{label}: {names[j]} moves at {ref_v[k, j]:.6g} rad/s at t = {k * h:.3f} s, not below "
            f"plant.safety.velocity_limit[{j}] = {vl[j]:g} rad/s; the run would stop there"
        )


@dataclass
class StopReport:
    """What the stop sequence sent."""

    hold_frames: int = 0
    disable_frames: int = 0
    errors: int = 0
    note: str = ""


def stop_sequence(
    plant: WallClockPlant, safe_command: np.ndarray, hold_s: float, hold_mode: str, h: float
) -> StopReport:
    """The hold, then zero torque with the drives disabled.

    No hold when nothing was ever sent with the drives enabled: drives this run
    never enabled must not be powered by its stop. ``hold_mode = "constant"``
    sends ``safe_command`` each period for ``hold_s``; ``"ramp"`` goes linearly from
    the last torque sent to ``safe_command`` over ``hold_s`` (the last is
    ``safe_command``). A failing send is counted and the sequence goes on: a
    dead bus must not end the hold early.
    """
    n = plant.n_joints
    rep = StopReport()
    if not plant.commanded:
        rep.note = "no command had been sent: no hold, only enable = 0"
        periods = 0
    else:
        periods = max(1, math.ceil(hold_s / h - 1e-9)) if hold_s > 0 else 0
    ramp = hold_mode == "ramp"
    start = np.array(plant.last_applied())
    t0 = time.perf_counter()
    for m in range(periods):
        delay = t0 + m * h - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        with suppress(Exception):
            plant.poll()  # keep the receive queue short; errors do not matter now
        tau = start + (safe_command - start) * ((m + 1) / periods) if ramp else safe_command
        try:
            plant.apply(tau)
            rep.hold_frames += n
        except Exception:  # noqa: BLE001 - a dead bus: keep trying until the hold ends
            rep.errors += 1
    try:
        plant.disable()
        rep.disable_frames += n
    except Exception:  # noqa: BLE001
        rep.errors += 1
    return rep
