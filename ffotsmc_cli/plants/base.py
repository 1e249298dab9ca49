"""What every plant is: a small base class, and the registry that finds one by ``plant.type``.

A plant knows only the plant. It reports the measured state, takes a torque, and
says what it really applied; it never sees the controller, the log or the CLI.
The loop drives it as

    x, xdot = plant.measure()          # at t = k h
    ... controller ...
    tau_applied = plant.apply(tau)     # after every limit of the plant's own

and feeds ``tau_applied`` to the log and to the observer (the SPO (16) must see
the input that acted on the plant, not the one that was asked for).

Its ``clock`` says which loop runs it: ``"lockstep"`` plants are simulations whose
``apply`` holds tau over one period and advances them by it (the lock-step loop,
``run/lockstep.py``); ``"wall"`` plants run on their own time and are driven by the
wall-clock loop with its safety stops (``run/realtime.py``, see
:class:`WallClockPlant`). No code outside this package branches on ``plant.type``.

Optional capabilities are declared, never probed: a plant whose
``capabilities`` hold :data:`KINEMATICS` implements :meth:`Plant.forward_kinematics`
and :meth:`Plant.end_effector` (its logs then carry Cartesian signals and its
runs get X/Y/Z rows in the MAE tables).

The registry (:data:`PLANTS`, after python-can's ``BACKENDS``) maps a built-in
``plant.type`` to ``"module:Class"``, imported only when used. A user's own plant
needs no change here: ``plant.type`` may be an import path (``"mypkg.arm:MyArm"``)
or the name of an entry point in the group :data:`ENTRY_POINT_GROUP`. Both work in
worker processes started by spawn and on remote workers, which re-import the
class by the same name. Such a plant declares the pydantic model of its
``[plant]`` table as ``config_model`` (``type`` included); the experiment config
validates the table with it.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.components import KINDS, component_class
from ffotsmc_cli.components import PLANTS as _PLANTS

#: Capability: forward kinematics and the end-effector position are available.
KINEMATICS = "kinematics"
#: Capability: :meth:`Plant.set_external_torque` adds a torque the controller does
#: not command (the ``[perturbation] external_torque``, ``plants/perturbed.py``).
EXTERNAL_TORQUE = "external_torque"

Clock = Literal["lockstep", "wall"]

#: Built-in plant types -> "module:Class" (imported on first use; ``components.py``).
PLANTS = _PLANTS
#: Entry-point group through which installed packages add plant types.
ENTRY_POINT_GROUP = KINDS["plant"][1]


#: Counts per revolution taken for a plant that measures its position exactly (the
#: SISO plant, an arm with ``encoder_counts_per_rev = 0``) when its start needs a
#: resolution: the 19-bit joint encoder of the simulated arms' default drive.
UNQUANTISED_COUNTS_PER_REV = 2**19


class StartPosition(NamedTuple):
    """A plant's start as config keys see it (:meth:`Plant.start_position`)."""

    #: The config key of the start position (``plant.initial_position``, ``plant.x0``).
    key: str
    #: Its value per joint (rad or m).
    nominal: list[float]
    #: One encoder count per joint (rad or m): the resolution of the start.
    count: list[float]
    #: The key takes one number, not a list (a single joint).
    scalar: bool = False


class PlantError(RuntimeError):
    """A plant could not be started or stopped working (one-line message)."""


class Plant(abc.ABC):
    """A plant with ``n_joints`` actuated joints, sampled every ``h`` seconds."""

    #: Which loop runs this plant (see the module docstring).
    clock: ClassVar[Clock] = "lockstep"
    #: Optional capabilities this plant implements, e.g. {KINEMATICS}.
    capabilities: ClassVar[frozenset[str]] = frozenset()
    #: For plug-in plants: the pydantic model of their ``[plant]`` table.
    config_model: ClassVar[Any] = None

    #: Number of actuated joints.
    n_joints: int
    #: Joint names, length n_joints.
    joint_names: list[str]
    #: Per joint: True for revolute (rad; errors in degrees), False for prismatic (m; mm).
    revolute: list[bool]
    #: Control period (s).
    h: float
    #: The plant's own torque limit per joint (N m), None where it has none.
    torque_limit: NDArray[np.float64] | None = None
    #: Measurement delay per joint (samples) the plant models; identification uses it.
    delay_samples: int | NDArray[np.int64] = 0
    #: Weight w of this period's torque in the central second difference of the
    #: position (``run/identify.py``): 1/2 for continuous physics.
    torque_weight: float = 0.5

    @classmethod
    @abc.abstractmethod
    def from_config(cls, cfg: Any, h: float) -> Plant:
        """Build the plant from its validated ``[plant]`` table and the sample time."""

    def connect(self) -> None:  # noqa: B027 - optional hook, nothing to do by default
        """Open what the plant needs (a bus, a simulation). Called once before the first tick."""

    @abc.abstractmethod
    def measure(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Measured joint positions and velocities now (rad or m, rad/s or m/s).

        The arrays may be the plant's own buffers, valid until the next :meth:`apply`."""

    @abc.abstractmethod
    def apply(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """Apply ``tau`` (N m or N) for the next period; return the torque actually applied.

        A lock-step plant holds it over one period and advances by it. The returned
        array may be overwritten by the next call.
        """

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the plant (idempotent)."""

    # Optional capabilities ------------------------------------------------------------

    def forward_kinematics(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Joint positions (N, n) -> end-effector positions (N, 3) in m, base frame."""
        raise NotImplementedError(f"{type(self).__name__} has no forward kinematics")

    def end_effector(self) -> NDArray[np.float64] | None:
        """Actual end-effector position now (m, base frame), None where unknown."""
        return None

    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Lower and upper position limits per joint (rad or m), None where unknown."""
        return None

    def log_metadata(self) -> dict[str, str]:
        """Extra metadata for the run's log. A plant whose joints follow a URDF says so here:
        ``urdf`` (its path) and ``urdf_joint_names`` (JSON, the URDF joints of the columns),
        optionally ``end_effector_link`` and ``end_effector_offset_m``; the log then gets
        /robot_description and /tf, and the replay and live view the 3D arm
        (``viewer/foxglove_topics.py``)."""
        return {}

    @classmethod  # noqa: B027 - optional hook, nothing to check by default
    def check_config(cls, cfg: Any) -> None:
        """What can be known of the plant's ``[plant]`` table without building the plant (a
        CAN arm: the interface, the DBC, the mapping against the limits); ValueError, one
        line. The config model calls it when it validates the table."""

    @classmethod
    def start_position(cls, cfg: Any) -> StartPosition | None:
        """Where a run of this ``[plant]`` table starts and how finely a real rig could
        know it, for ``compare --repeats`` (``run/repeats.py``); None: the plant has no
        start to perturb (the default: then repeats are refused with one line)."""
        return None

    def compiled_part(self) -> Any:
        """What the plant declares for a compiled lock-step tick (``run/lockstep.py``:
        the simulated arms' ``plants.arm_model.CompiledArm``), or None: the loop then
        calls :meth:`measure` and :meth:`apply`."""
        return None

    def set_external_torque(self, tau_ext: NDArray[np.float64]) -> None:
        """Add ``tau_ext`` (N m, per joint) to the joints' dynamics from the next
        :meth:`apply` on, outside every actuator limit (capability EXTERNAL_TORQUE)."""
        raise NotImplementedError(f"{type(self).__name__} takes no external torque")

    def __enter__(self) -> Plant:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class WallClockPlant(Plant):
    """A plant that runs on its own time (a real arm, or one emulated behind its bus).

    The wall-clock loop calls, per period: :meth:`measure`, :meth:`feedback_age`,
    :meth:`health`, then its own limit checks, the controller, and :meth:`apply`
    (or :meth:`check_command` in a dry run); at the end the stop sequence of
    ``run/safety.py`` through :meth:`apply` and :meth:`disable`.
    """

    clock: ClassVar[Clock] = "wall"
    #: True once a torque has been sent with the drives enabled (the stop then holds).
    commanded: bool = False

    @abc.abstractmethod
    def start(self, timeout_s: float) -> float:
        """Wait for feedback from every joint and synchronise with it.

        Returns the time (``time.perf_counter`` s) the loop's schedule is built on;
        raises :class:`PlantFault` with the reason when the plant cannot start.
        """

    @abc.abstractmethod
    def latest(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The newest feedback already received (x, xdot), without polling or waiting."""

    @abc.abstractmethod
    def feedback_age(self, now_s: float) -> tuple[int, float]:
        """The joint with the oldest fresh feedback and its age (s, wall clock)."""

    @abc.abstractmethod
    def health(self) -> str | None:
        """A reason the run must stop now (drive fault, drive disabled), or None."""

    def saturated(self, xdot: NDArray[np.float64]) -> str | None:
        """A reading at its sensor's rail (the true value is beyond it), or None."""
        return None

    @abc.abstractmethod
    def check_command(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        """What :meth:`apply` would send for ``tau``, without sending (dry runs)."""

    @abc.abstractmethod
    def disable(self) -> None:
        """Command zero torque with the drives disabled (the end of every stop)."""

    def poll(self) -> None:  # noqa: B027 - optional hook
        """Take what arrived from the plant without waiting (used while holding)."""

    @abc.abstractmethod
    def last_applied(self) -> NDArray[np.float64]:
        """The torque sent last (N m)."""

    def counters(self) -> dict[str, float]:
        """Traffic statistics for the log's end record (frames, errors)."""
        return {}

    def halt(self) -> str:
        """Stop what the plant runs beside the loop (an in-process emulated robot) before
        the log closes; return its error, if it died ('' otherwise)."""
        return ""


class PlantFault(PlantError):
    """A condition of the plant that must stop the run (one-line reason)."""


def plant_class(type_name: str) -> type[Plant]:
    """The class for ``plant.type``: a built-in name, ``"module:Class"``, or an entry point.

    Raises :class:`ValueError` (one line) for a name that finds no plant class.
    """
    return component_class("plant", type_name)  # type: ignore[return-value]


def make_plant(cfg: Any, h: float) -> Plant:
    """The plant named by ``cfg.type``, built from its config (not yet connected)."""
    return plant_class(cfg.type).from_config(cfg, h)
