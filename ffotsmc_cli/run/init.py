"""``ffotsmc init``: a first experiment config for a new arm, from its model file alone.

Every choice is a stated rule, and each is written as a comment beside the key it
sets in the config:

* Joints: the ``[plant]`` table's own defaults (``config/pybullet.py``): the robot
  model's actuated joints if ffotsmc knows it (``config/robots.py``), else every
  revolute joint; every other movable joint locked at its home position.
* Home pose: each actuated joint at the middle of its position range (0 where the
  range is unlimited or wider than a turn each way).
* Task (:func:`task_waypoints`): an assembly-like two-stage task in joint space
  around home -- above a part, down to grab it, up, home; above a fixture on the
  other side, down to assemble, up, home. Each joint's excursion is at most
  ``MAX_EXCURSION_RAD`` and 70 % of its room to the nearer limit; each move is a
  quintic whose peak speed stays under half the joint's velocity limit (the
  model's, else ``DEFAULT_VELOCITY_RAD_S``) and whose peak acceleration stays under
  ``ACCELERATION_RAD_S2``; the waypoint file's limits are the model's position
  limits and those speeds.
* Mo, Co: identified on the simulated model (``run/identify.py``, eq. (2)) at the
  task's mean pose, starting from the diagonal of the model's mass matrix at home.
* Gains: those of the shipped iiwa configs, on every joint: lambda1 = eta = 10
  (below the observer's and the fractional surface's limits at h = 2 ms,
  configs/sim-iiwa/assembly.toml), k1 = 10, k2 = 0.2, k3 = 0.01 (the middle of
  section 4.2.1's per-joint ranges), Table 1's orders, memory 50, eps 1e-3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Largest excursion of a joint from home in the task (rad).
MAX_EXCURSION_RAD = 0.5
#: Velocity limit of a joint whose model gives none (rad/s).
DEFAULT_VELOCITY_RAD_S = 1.0
#: Peak acceleration of the task's moves (rad/s^2).
ACCELERATION_RAD_S2 = 1.0
#: Shortest move and dwell of the task (s).
MIN_MOVE_S = 2.0
DWELL_S = 1.0
#: The comment of the first identification pass's guess.
GUESS_COMMENT = "# The first guess: the diagonal of the model's mass matrix at home, rotor included."

#: The gains rule (module docstring).
GAINS = {"lambda1": 10.0, "eta": 10.0, "k1": 10.0, "k2": 0.2, "k3": 0.01}

#: The task's shape: per joint (cycled for more joints), the direction of the move to
#: the part (the fixture is on the other side) and of the move down to grab it.
_TOWARDS = [1.0, 0.5, 0.5, -0.5, 0.5, -0.5, 1.0]
_DOWN = [0.0, 0.3, 0.0, 0.3, 0.0, 0.3, 0.0]


@dataclass
class Joint:
    name: str
    lower: float
    upper: float
    velocity: float | None


def home_pose(joints: list[Joint]) -> list[float]:
    """Each joint at the middle of its range; 0 where it is unlimited or wider than 2 pi."""
    out = []
    for j in joints:
        if not (math.isfinite(j.lower) and math.isfinite(j.upper)) or j.upper - j.lower >= 4 * math.pi:
            out.append(0.0)
        else:
            out.append(0.5 * (j.lower + j.upper))
    return out


def _pattern(base: list[float], n: int) -> np.ndarray:
    return np.array([base[j % len(base)] for j in range(n)])


def task_waypoints(
    joints: list[Joint], home: list[float]
) -> tuple[list[tuple[str, list[float], float]], float]:
    """(name, position, dwell) of each waypoint and the move time (module docstring)."""
    n = len(joints)
    q0 = np.array(home)
    lo = np.array([j.lower for j in joints])
    hi = np.array([j.upper for j in joints])
    room = np.minimum(q0 - lo, hi - q0)
    towards, down = _pattern(_TOWARDS, n), _pattern(_DOWN, n)
    reach = np.abs(towards) + np.abs(down)
    amp = np.minimum(MAX_EXCURSION_RAD, 0.7 * room / reach)
    part = q0 + amp * towards
    fixture = q0 - amp * towards
    grab, assemble = part + amp * down, fixture + amp * down
    plan = [
        ("home", q0, 1.5),
        ("above part", part, 0.5),
        ("grab", grab, 1.5),
        ("pick up", part, 0.5),
        ("home", q0, 1.0),
        ("above fixture", fixture, 0.5),
        ("assemble", assemble, 1.5),
        ("retreat", fixture, 0.5),
        ("home", q0, 2.0),
    ]
    vmax = np.array([j.velocity or DEFAULT_VELOCITY_RAD_S for j in joints])
    d = max(float(np.max(np.abs(b[1] - a[1]) / vmax)) for a, b in zip(plan, plan[1:], strict=False))
    dd = max(float(np.max(np.abs(b[1] - a[1]))) for a, b in zip(plan, plan[1:], strict=False))
    # A quintic over T: peak speed 1.875 d / T, peak acceleration 5.77 d / T^2.
    T = max(MIN_MOVE_S, 1.875 * d / 0.5, math.sqrt(5.774 * dd / ACCELERATION_RAD_S2))
    T = math.ceil(T * 2.0) / 2.0
    return [(nm, [float(v) for v in q], dw) for nm, q, dw in plan], T


def _num(v: float) -> str:
    return f"{v:.6g}"


def _list(vs: list[float]) -> str:
    return "[" + ", ".join(_num(v) for v in vs) + "]"


def waypoint_file(joints: list[Joint], model_label: str) -> tuple[str, list[float], float]:
    """The task's waypoint file text, its start pose and its duration (s)."""
    home = home_pose(joints)
    plan, T = task_waypoints(joints, home)
    lo = [j.lower if math.isfinite(j.lower) else -2 * math.pi for j in joints]
    hi = [j.upper if math.isfinite(j.upper) else 2 * math.pi for j in joints]
    vmax = [j.velocity or DEFAULT_VELOCITY_RAD_S for j in joints]
    lines = [
        f"# A first task for {model_label}, written by `ffotsmc init` (rules in ffotsmc_cli/run/init.py):",
        "# home = the middle of each joint's range; two stages in joint space around it (above a",
        "# part, grab, pick up, home; above a fixture on the other side, assemble, retreat, home).",
        f"# Excursions at most {MAX_EXCURSION_RAD} rad and 70 % of each joint's room to its nearer limit;",
        f"# every move {T:g} s (quintic: peak speed under half the velocity limit, peak acceleration",
        f"# under {ACCELERATION_RAD_S2:g} rad/s^2). Not checked against obstacles or the workspace:",
        "# replace it with your own task.",
        "",
        f'description = "First task of ffotsmc init for {model_label}"',
        'units = "rad"',
        "",
        "[limits]",
        "# The model's position limits (+-2 pi where it gives none) and velocity limits",
        f"# ({DEFAULT_VELOCITY_RAD_S:g} rad/s where it gives none).",
        f"position_min = [{', '.join(repr(float(v)) for v in lo)}]",
        f"position_max = [{', '.join(repr(float(v)) for v in hi)}]",
        f"velocity_max = [{', '.join(repr(float(v)) for v in vmax)}]",
        f"acceleration_max = {_list([ACCELERATION_RAD_S2] * len(joints))}",
    ]
    t = 0.0
    for k, (name, q, dwell) in enumerate(plan):
        if k:
            t += T
        lines += ["", "[[waypoint]]", f'name = "{name}"', f"time_s = {_num(t)}", f"position = {_list(q)}"]
        lines.append(f"dwell_s = {_num(dwell)}")
        t += dwell
    return "\n".join(lines) + "\n", home, t


def model_entry(model: str, engine: str) -> tuple[str, str]:
    """The ``[plant]`` key for the model (``urdf`` or ``model``) and its TOML value."""
    key = "model" if model.lower().endswith(".xml") else "urdf"
    return key, '"' + model.replace("\\", "\\\\").replace('"', '\\"') + '"'


def config_text(
    *,
    name: str,
    engine: str,
    model: str,
    task_file: str,
    exp_plant,  # noqa: ANN001 - the validated draft [plant] table
    joints: list[Joint],
    home: list[float],
    duration: float,
    mo: list[float],
    co: list[float] | None,
    ident_comment: str,
    title: str | None,
    ee_link: str,
) -> str:
    """The experiment config (module docstring); ``co`` None: the drive's viscous friction."""
    n = len(joints)
    key, value = model_entry(model, engine)
    locked = exp_plant.locked_positions
    act = exp_plant.actuator
    robot = f"the {title}" if title else "this robot"
    src = (
        "config/robots.py (its defaults for this robot, with sources)"
        if title
        else ("the rule of config/robots.py from the torque limits (the model's effort limits)")
    )
    lines = [
        f'name = "{name}"',
        f'description = "First config of ffotsmc init for {model}: {n} joints, the task of {task_file}"',
        "",
        "[run]",
        "sample_time_s = 0.002",
        f"# duration: the task's own length, {duration:g} s.",
        "",
        "[plant]",
        f'type = "{engine}"',
        f"{key} = {value}",
        "# Actuated: the [plant] defaults (config/robots.py knows "
        + ("this robot" if title else "no defaults for this robot: every revolute joint")
        + ").",
        f"joint_names = [{', '.join(chr(34) + j.name + chr(34) for j in joints)}]",
    ]
    if locked:
        lines.append("# Every other movable joint is locked (a fixed joint) at its home position:")
        lines.append("locked_joints = { " + ", ".join(f"{k} = {_num(v)}" for k, v in locked.items()) + " }")
    lines += [
        "# End effector: "
        + ("the robot's default link" if title else "the child link of the last actuated joint")
        + ".",
        f'end_effector_link = "{ee_link}"',
        "# Start where the task starts (home: the middle of each joint's range).",
        f"initial_position = {_list(home)}",
        "",
        "[plant.actuator]",
        f"# The drive model of {robot}, from {src}; replace with your drives' data.",
        f"rotor_inertia = {_list(act.rotor_inertia)}",
        f"viscous = {_list(act.viscous)}",
        f"coulomb = {_list(act.coulomb)}",
        f"torque_limit = {_list(act.torque_limit)}",
        "",
        "[trajectory]",
        'type = "waypoints"',
        f'file = "{task_file}"',
        "",
        "[controller]",
        'variant = "FFOTSMCSPO"',
        "# Gains by one rule on every joint (ffotsmc_cli/run/init.py): the shipped iiwa configs'",
        "# lambda1 = eta = 10 (below the SPO's and the fractional surface's limits at 2 ms;",
        "# configs/sim-iiwa/assembly.toml says why), k1 = 10, k2 = 0.2, k3 = 0.01 (the middle of",
        "# the paper's section 4.2.1 ranges). Table 1's orders for every variant.",
    ]
    for k, v in GAINS.items():
        lines.append(f"{k} = {_list([v] * n)}")
    lines += [ident_comment.rstrip("\n"), f"Mo = {_list(mo)}", f"Co = {_list(co or act.viscous)}"]
    lines += [
        "memory = 50   # GL terms, eq. (35), as on the paper's robot",
        "",
        "[observer]",
        "# g1, g2 from the design rule of eq. (17) (docs/config.md); eps well above the",
        "# encoder's 1.2e-5 rad quantum.",
        "eps = 1e-3",
    ]
    return "\n".join(lines) + "\n"


#: What to check before the config goes onto a real arm (printed by ``ffotsmc init``).
HARDWARE_CHECKLIST = """Before this config goes onto the real arm (plant.type = "can", docs/can.md):
  1. Joint names, order, axis directions and zero positions match the drives (a sign error is a runaway).
  2. The task's waypoints and limits against the arm's data sheet and its workspace (init checked
     only the model's limits, not obstacles, the table or self-collision).
  3. The torque limits: set controller.torque_limit and [plant.safety] below the drives' peak torque.
  4. Mo and Co identified on the real arm (`ffotsmc identify` on the CAN config, --dry-run first);
     the simulated values here are only a start.
  5. The locked joints are really held on the arm (brakes or a position loop of their own).
  6. Encoder resolution and measurement delay (plant.actuator here; the bus timing on hardware).
  7. The gains: run the task slower first and watch the tracking error and the torque.
"""
