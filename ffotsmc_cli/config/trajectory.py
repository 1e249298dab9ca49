"""[trajectory]: what the joints are asked to follow, and the files that describe it.

Four kinds (``type``): ``constant``, ``sine``, ``waypoints`` (a TOML file of
waypoints joined by quintics, :class:`WaypointFile`) and ``csv`` (pre-sampled);
the runtime classes are in ``control/trajectory.py``. Limits, where a file gives
them, are checked at load time (:class:`LimitsConfig`).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from ffotsmc_cli.config.types import (
    MAX_CONFIG_BYTES,
    MAX_CSV_BYTES,
    FloatList,
    PositiveList,
    _Model,
    existing_file,
)


class LimitsConfig(_Model):
    """Joint limits a trajectory is checked against (units of the trajectory)."""

    position_min: FloatList
    position_max: FloatList
    velocity_max: PositiveList
    acceleration_max: PositiveList | None = None

    @model_validator(mode="after")
    def _order(self) -> LimitsConfig:
        lo, hi = self.position_min, self.position_max
        if len(lo) == len(hi) or len(lo) == 1 or len(hi) == 1:
            m = max(len(lo), len(hi))
            lo2 = lo * m if len(lo) == 1 else lo
            hi2 = hi * m if len(hi) == 1 else hi
            bad = [j + 1 for j in range(m) if not lo2[j] < hi2[j]]
            if bad:
                raise ValueError(f"limits: position_min must be below position_max (joints {bad})")
        return self


class WaypointTrajectoryConfig(_Model):
    """[trajectory] type = "waypoints": a TOML waypoint file (format in trajectory.py)."""

    type: Literal["waypoints"]
    #: The waypoint file, relative to this config.
    file: str
    #: Stretch time by this factor (> 1 slower); the limit check uses the result.
    time_scale: float = Field(1.0, gt=0, le=100)

    @field_validator("file")
    @classmethod
    def _file(cls, v: str, info: ValidationInfo) -> str:
        return existing_file(v, info, "trajectory file", MAX_CONFIG_BYTES)


class CsvTrajectoryConfig(_Model):
    """[trajectory] type = "csv": pre-sampled x_d (and optionally xdot_d, xddot_d)."""

    type: Literal["csv"]
    #: The CSV file, relative to this config (format in trajectory.py).
    file: str
    #: Unit of positions (and their derivatives) in the file.
    units: Literal["rad", "deg"] = "rad"
    #: Sample spacing of the file when it has no ``t`` column (s).
    sample_time_s: float | None = Field(None, gt=0)
    #: Optional limits to check the samples against (in ``units``).
    limits: LimitsConfig | None = None

    @field_validator("file")
    @classmethod
    def _file(cls, v: str, info: ValidationInfo) -> str:
        return existing_file(v, info, "trajectory file", MAX_CSV_BYTES)


class Waypoint(_Model):
    name: str = ""
    time_s: float = Field(ge=0)
    position: list[float]
    dwell_s: float = Field(0.0, ge=0)
    via: bool = False
    velocity: list[float] | None = None


class WaypointFile(_Model):
    description: str = ""
    units: Literal["deg", "rad"]
    limits: LimitsConfig
    waypoint: list[Waypoint] = Field(min_length=2)


class ConstantTrajectory(_Model):
    """x_d constant (a regulator, as the paper's SISO case with x_d = 0)."""

    type: Literal["constant"]
    position: FloatList = Field(default_factory=lambda: [0.0])


class SineTrajectory(_Model):
    """x_d = offset + amplitude sin(2 pi frequency t), per joint."""

    type: Literal["sine"]
    amplitude: FloatList
    frequency_hz: PositiveList
    offset: FloatList = Field(default_factory=lambda: [0.0])


TrajectoryConfig = Annotated[
    ConstantTrajectory | SineTrajectory | WaypointTrajectoryConfig | CsvTrajectoryConfig,
    Field(discriminator="type"),
]
