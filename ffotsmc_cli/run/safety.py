"""What keeps a wall-clock plant safe that does not depend on the plant: limits and the stop.

* :func:`check_reference`: every sample of the reference inside ``[plant.safety]``,
  before the bus is even opened;
* :func:`stop_sequence`: the orderly stop that ends every wall-clock run, whatever
  ended it (see ``run/realtime.py``);
* :func:`run_limits` and :func:`check_reference_limits`: the ``[limits]`` table
  merged with the plant's joint limits, and every sample of the reference (of any
  trajectory kind) checked against them, at validate time and before a run;
  :meth:`RunLimits.violation` is the tracking-bound check of a simulated run's
  every tick (``run/lockstep.py``).
"""

from __future__ import annotations

import math
import time
from contextlib import suppress
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

import ffotsmc_cli.config as C
from ffotsmc_cli.jit import kernel, warm_up_with
from ffotsmc_cli.plants.base import WallClockPlant


def check_reference(
    plant: Any, ref_x: np.ndarray, ref_v: np.ndarray, h: float, label: str = "trajectory", k0: int = 0
) -> None:
    """Every sample of the reference inside ``[plant.safety]``, before the arm moves.

    x_d within [position_min, position_max] and |xdot_d| strictly below
    velocity_limit, per joint and sample; otherwise a one-line ConfigError naming
    the joint, the first offending sample's time and value, and the limit. ``k0``:
    the index of the first sample given (a reference checked in pieces).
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
            f"{label}: {names[j]} is at {ref_x[k, j]:.6g} rad at t = {(k0 + k) * h:.3f} s, outside "
            f"plant.safety.position_min/position_max[{j}] = [{pmin[j]:g}, {pmax[j]:g}]; "
            "the run would stop there"
        )
    bad = ~(np.abs(ref_v) < vl)
    if bad.any():
        k, j = (int(i) for i in np.argwhere(bad)[0])
        raise C.ConfigError(
            f"{label}: {names[j]} moves at {ref_v[k, j]:.6g} rad/s at t = {(k0 + k) * h:.3f} s, not below "
            f"plant.safety.velocity_limit[{j}] = {vl[j]:g} rad/s; the run would stop there"
        )


#: What :meth:`RunLimits.within`'s check returns when a tick ends the run.
NOT_FINITE, OUT_OF_LIMITS = 1, 2


@kernel
def check_tick(
    k: int,
    x: np.ndarray,
    xdot: np.ndarray,
    tau: np.ndarray,
    e: np.ndarray,
    bounds: np.ndarray,
    errors: np.ndarray,
    ee: np.ndarray,
    ee_ref: np.ndarray,
    ee_errors: np.ndarray,
) -> int:
    """0, NOT_FINITE or OUT_OF_LIMITS for tick ``k``; ``bounds`` = rows (tracking bound,
    mid-range, half-range) per joint. NaN fails every comparison, so it is out of
    the limits too, but non-finite is reported first. Records the tick's errors for
    the run's tables: ``errors[k] = e`` and, where ``ee_errors`` has rows,
    ``ee_errors[k] = ee - ee_ref[k]``."""
    n = bounds.shape[1]
    if x.shape[0] != n or xdot.shape[0] != n or tau.shape[0] != n or e.shape[0] != n or errors.shape[1] != n:
        raise ValueError("tick check: x, xdot, tau and e need one value per joint")
    for j in range(n):
        errors[k, j] = e[j]
    if ee_errors.shape[0] > 0:
        for i in range(3):
            ee_errors[k, i] = ee[i] - ee_ref[k, i]
    for j in range(n):
        if not (math.isfinite(x[j]) and math.isfinite(xdot[j]) and math.isfinite(tau[j])):
            return NOT_FINITE
    for j in range(n):
        if not (abs(e[j]) <= bounds[0, j] and abs(x[j] - bounds[1, j]) <= bounds[2, j]):
            return OUT_OF_LIMITS
    return 0


@warm_up_with
def _warm_up() -> None:
    one, row3 = np.ones(1), np.ones((1, 3))
    check_tick(0, one, one, one, one, np.ones((3, 1)), np.ones((1, 1)), np.ones(3), row3, row3.copy())


@dataclass
class RunLimits:
    """Per-joint bounds a run must keep (rad, rad/s, rad/s^2; m for a prismatic joint).

    Position: the ``[limits]`` table's intersected with the plant's joint limits;
    velocity and acceleration: the table's (inf where unset). ``source`` names
    where each joint's position limits come from, for the messages.
    """

    names: list[str]
    tracking_max: np.ndarray
    position_min: np.ndarray
    position_max: np.ndarray
    velocity_max: np.ndarray
    acceleration_max: np.ndarray
    position_source: list[str]

    def tick_check(
        self, errors: np.ndarray, ee_ref: np.ndarray | None = None, ee_errors: np.ndarray | None = None
    ) -> Callable[[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None], int]:
        """The per-tick test of a simulated run, ``check(k, x, xdot, tau, e, ee)``: 0 when
        the state and torque are finite, |e| is within the tracking bound and x within
        the position limits; :data:`NOT_FINITE` or :data:`OUT_OF_LIMITS` otherwise
        (:meth:`violation` then says which joint). It also records the tick's errors
        for the run's tables: e into ``errors[k]`` (planned, n) and, with an end
        effector, ee - ee_ref[k] into ``ee_errors[k]`` (planned, 3). One compiled call
        (:func:`check_tick`), as the loop pays it every tick."""
        bounds, errors, ee_ref, ee_errors = self.check_args(errors, ee_ref, ee_errors)
        no_ee = np.zeros(3)

        def check(
            k: int, x: np.ndarray, xdot: np.ndarray, tau: np.ndarray, e: np.ndarray, ee: np.ndarray | None
        ) -> int:
            ee = no_ee if ee is None else ee
            return check_tick(k, x, xdot, tau, e, bounds, errors, ee, ee_ref, ee_errors)

        return check

    def check_args(
        self, errors: np.ndarray, ee_ref: np.ndarray | None = None, ee_errors: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(bounds, errors, ee_ref, ee_errors) for :func:`check_tick` (see :meth:`tick_check`)."""
        big = 1e300  # a one-sided limit as a finite range, so mid and half stay finite
        lo, hi = np.maximum(self.position_min, -big), np.minimum(self.position_max, big)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        bounds = np.ascontiguousarray(np.vstack([self.tracking_max, mid, half]))
        if ee_errors is None or ee_ref is None:
            ee_ref = ee_errors = np.zeros((0, 3))
        return bounds, errors, ee_ref, ee_errors

    def violation(self, k: int, h: float, x: np.ndarray, e: np.ndarray) -> str:
        """Why tick k breaks the limits ("" when it does not): |e| above the tracking
        bound or x outside the position limits."""
        t = f"t = {k * h:.3f} s (sample {k})"
        over = np.flatnonzero(~(np.abs(e) <= self.tracking_max))
        if over.size:
            j = int(over[0])
            return (
                f"{self.names[j]}: tracking error {e[j]:.6g} at {t} exceeds "
                f"limits.tracking_error_max = {self.tracking_max[j]:g}"
            )
        out = np.flatnonzero(~((x >= self.position_min) & (x <= self.position_max)))
        if not out.size:
            return ""
        j = int(out[0])
        return (
            f"{self.names[j]} at {x[j]:.6g} at {t} left its position limits "
            f"[{self.position_min[j]:g}, {self.position_max[j]:g}] ({self.position_source[j]})"
        )


def run_limits(exp: C.Experiment, plant: Any = None) -> RunLimits:
    """The ``[limits]`` table of ``exp`` merged with ``plant.joint_limits()`` (if a plant is given)."""
    n, lim = exp.n_joints, exp.limits

    def arr(v: list[float] | None, default: float) -> np.ndarray:
        return np.array(C.per_joint(v, n, default=default), dtype=np.float64)

    lo, hi = arr(lim.position_min, -math.inf), arr(lim.position_max, math.inf)
    src = ["limits.position_min/max" if lim.position_min or lim.position_max else "none"] * n
    names = list(getattr(plant, "joint_names", None) or [f"joint{j + 1}" for j in range(n)])
    own = plant.joint_limits() if plant is not None else None
    if own is not None:
        plo, phi = (np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)) for a in own)
        for j in range(n):
            if plo[j] > lo[j] or phi[j] < hi[j]:
                src[j] = "the plant's joint limits" if src[j] == "none" else src[j] + " and the plant's"
        lo, hi = np.maximum(lo, plo), np.minimum(hi, phi)
    return RunLimits(
        names=names,
        tracking_max=arr(lim.tracking_error_max, math.inf),
        position_min=lo,
        position_max=hi,
        velocity_max=arr(lim.velocity_max, math.inf),
        acceleration_max=arr(lim.acceleration_max, math.inf),
        position_source=src,
    )


def check_reference_limits(
    limits: RunLimits, ref_x: np.ndarray, ref_v: np.ndarray, ref_a: np.ndarray, h: float, k0: int = 0
) -> None:
    """Every sample of the reference x_d, xdot_d, xddot_d inside ``limits``, or one
    ConfigError line naming the joint, the first offending sample and the limit
    (``k0``: the index of the first sample given)."""
    names = limits.names
    checks = (
        ("position", ref_x, ~((ref_x >= limits.position_min) & (ref_x <= limits.position_max)), None),
        ("velocity", ref_v, ~(np.abs(ref_v) <= limits.velocity_max), "limits.velocity_max"),
        ("acceleration", ref_a, ~(np.abs(ref_a) <= limits.acceleration_max), "limits.acceleration_max"),
    )
    for what, ref, bad, key in checks:
        if bad.any():
            k, j = (int(i) for i in np.argwhere(bad)[0])
            if key is None:
                bound = (
                    f"outside its position limits [{limits.position_min[j]:g}, {limits.position_max[j]:g}] "
                    f"({limits.position_source[j]})"
                )
            else:
                bound = f"beyond {key}[{j}] = {getattr(limits, what + '_max')[j]:g}"
            raise C.ConfigError(
                f"trajectory: {names[j]} {what} {ref[k, j]:.6g} at t = {(k0 + k) * h:.3f} s is {bound}"
            )


def validate_reference(
    exp: C.Experiment, chunks: Iterable[tuple[int, np.ndarray, np.ndarray, np.ndarray]]
) -> None:
    """What ``validate`` checks of the sampled reference: the checks :func:`prepare`
    makes before a run. ``chunks``: (index of the first sample, x_d, xdot_d, xddot_d)
    in pieces, so that checking a long run never holds all of it. A lock-step plant
    is built (and closed) for its joint limits; a wall-clock plant's bus is never
    opened (``[plant.safety]`` instead)."""
    from ffotsmc_cli.plants.base import make_plant, plant_class

    h = exp.run.sample_time_s
    if plant_class(exp.plant.type).clock == "wall":
        limits = run_limits(exp)
        for k0, ref_x, ref_v, ref_a in chunks:
            check_reference(exp.plant, ref_x, ref_v, h, k0=k0)
            check_reference_limits(limits, ref_x, ref_v, ref_a, h, k0)
        return
    plant, own = None, run_limits(exp)
    try:
        for k0, ref_x, ref_v, ref_a in chunks:
            check_reference_limits(own, ref_x, ref_v, ref_a, h, k0)
            if plant is None:
                plant = make_plant(exp.plant, h)
                plant.connect()
                limits = run_limits(exp, plant)
            check_reference_limits(limits, ref_x, ref_v, ref_a, h, k0)
    finally:
        if plant is not None:
            plant.close()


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
