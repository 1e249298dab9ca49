"""Sweep files: a base experiment, axes over its keys, and the points they make.

A sweep file is told apart from an experiment config by its ``[sweep]`` table::

    [sweep]
    name = "siso-montecarlo"
    base = "../siso/paper-fig3.toml"   # relative to this file, or a built-in name
    variants = "all"                   # or a list
    samples = 20                       # Monte-Carlo draws (when an axis is random)
    seed = 2026

    [set]                              # fixed overrides, as --set gives them
    "run.duration_s" = 2.0

    [[axis]]                           # a grid axis: every value
    key = "plant.x0"
    values = [0.0, 0.01, 0.1]

    [[axis]]                           # a random axis: one draw per sample
    key = ["controller.lambda1", "controller.eta"]   # one value for several keys
    distribution = "lognormal"
    mean = 2.3
    sigma = 0.5
    op = "scale"                       # multiply the base value instead of replacing it

Grid axes form their product; the random axes together form one block of
``samples`` draws, so there are ``product(len(values)) * samples`` points. Each
random axis has its own generator (``numpy.random.default_rng([seed, axis])``, or
the axis's own ``seed``), so adding an axis does not change the others' draws.
Every point also gets a seed of its own for ``perturbation.seed`` (noise, random
torques), and every variant runs every point with the same overrides and seed:
the runs are paired.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator, model_validator

from ffotsmc_cli.config.overrides import Override, check_key
from ffotsmc_cli.config.types import ConfigError
from ffotsmc_cli.control.controller import PAPER_ORDER
from ffotsmc_cli.run.controllers import in_paper_order

#: Most points a sweep may make (each is run once per variant).
MAX_POINTS = 100_000
#: Keys the runner sets for every run, whatever an axis or [set] says, and what sets them:
#: sweeping one would record values that were never used.
RUNNER_KEYS = {
    "perturbation.seed": "each point has its own seed, drawn from sweep.seed",
    "controller.variant": "every run has its variant, from sweep.variants",
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


Keys = Annotated[list[str], Field(min_length=1)]


def _keys(v: Any) -> Any:
    return [v] if isinstance(v, str) else v


class _Axis(_Strict):
    key: Keys
    #: "set" replaces the base value, "scale" multiplies it, "add" adds to it.
    op: Literal["set", "scale", "add"] = "set"

    _k = field_validator("key", mode="before")(_keys)

    @field_validator("key")
    @classmethod
    def _dotted(cls, v: list[str]) -> list[str]:
        for k in v:
            check_key(k)  # the same key syntax as --set
        return v


class GridAxis(_Axis):
    values: list[Any] = Field(min_length=1)


#: A number, never a boolean (``low = true`` is no bound).
Number = Annotated[float, Strict()]


class UniformAxis(_Axis):
    distribution: Literal["uniform"]
    low: Number
    high: Number
    seed: int | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _order(self) -> UniformAxis:
        if not self.low < self.high:
            raise ValueError(f"low must be below high, given low = {self.low}, high = {self.high}")
        if not math.isfinite(self.high - self.low):  # numpy cannot draw from it
            raise ValueError(f"high - low overflows, given low = {self.low}, high = {self.high}")
        return self


class NormalAxis(_Axis):
    distribution: Literal["normal"]
    mean: Number
    std: Number = Field(gt=0)
    seed: int | None = Field(None, ge=0)


class LognormalAxis(_Axis):
    """exp(N(mean, sigma^2)), as numpy's ``lognormal(mean, sigma)``: the median is exp(mean)."""

    distribution: Literal["lognormal"]
    mean: Number
    sigma: Number = Field(gt=0)
    seed: int | None = Field(None, ge=0)


class ChoiceAxis(_Axis):
    distribution: Literal["choice"]
    values: list[Any] = Field(min_length=1)
    seed: int | None = Field(None, ge=0)


RandomAxis = UniformAxis | NormalAxis | LognormalAxis | ChoiceAxis


def _axis_kind(v: Any) -> str:
    if isinstance(v, dict) and "distribution" in v:
        return str(v["distribution"])
    return "grid"


class SweepTable(_Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9._-]+$")
    description: str = ""
    base: str = Field(min_length=1)
    variants: list[str] | Literal["all"] = "all"
    samples: int | None = Field(None, ge=1, le=MAX_POINTS)
    seed: int = Field(0, ge=0, lt=2**63)
    #: Metrics besides the MAE and the peak error, computed for every run
    #: (``compare --metrics`` names: chattering, effort, settling, ...); ``sweep report
    #: --metric`` reports any of them.
    metrics: list[str] = Field(default_factory=list)

    @field_validator("metrics")
    @classmethod
    def _metrics(cls, v: list[str]) -> list[str]:
        from ffotsmc_cli.analysis.metrics import expand

        return [m for m in expand(v) if m != "mae"] if v else []

    @field_validator("variants", mode="before")
    @classmethod
    def _variants(cls, v: Any) -> Any:
        if isinstance(v, str) and v.strip().lower() == "all":
            return "all"
        if isinstance(v, str):
            v = [s for s in v.split(",") if s.strip()]
        if isinstance(v, list):
            if not v:
                raise ValueError("no variant given; use 'all' or a list")
            return list(dict.fromkeys(str(x).strip() for x in v))
        return v


class SweepFile(_Strict):
    sweep: SweepTable
    set: dict[str, Any] = Field(default_factory=dict)
    axis: list[dict[str, Any]] = Field(default_factory=list)


@dataclass(frozen=True)
class Point:
    """One point of a sweep: its index, where it lies, its overrides and its seed."""

    index: int
    grid: int
    draw: int
    seed: int
    overrides: tuple[Override, ...]
    #: The axis values of this point, key -> value (what the results table shows).
    params: dict[str, Any] = field(hash=False)


@dataclass
class Sweep:
    """A validated sweep file."""

    path: Path
    text: str
    name: str
    description: str
    base: Path
    variants: list[str]
    samples: int
    seed: int
    fixed: list[Override]
    grid: list[GridAxis]
    random: list[RandomAxis]
    #: Metrics computed per run besides the MAE and the peak error.
    metrics: list[str] = field(default_factory=list)

    @property
    def fingerprint(self) -> str:
        """What a resumed sweep must match (the file's text)."""
        return hashlib.sha256(self.text.encode()).hexdigest()

    @property
    def n_points(self) -> int:
        return math.prod(len(a.values) for a in self.grid) * self.samples

    def points(self) -> list[Point]:
        """Every point, in a stable order: grid-major, then draw."""
        draws = [self._draw(i, a) for i, a in enumerate(self.random)]
        combos = list(itertools.product(*(a.values for a in self.grid))) or [()]
        out: list[Point] = []
        for g, combo in enumerate(combos):
            for d in range(self.samples):
                index = g * self.samples + d
                ovs = list(self.fixed)
                params: dict[str, Any] = {}
                for axis, value in [
                    *zip(self.grid, combo, strict=True),
                    *((a, v[d]) for a, v in zip(self.random, draws, strict=True)),
                ]:
                    for key in axis.key:
                        ovs.append(Override(key, _OPS[axis.op], value))
                    params[_label(axis)] = value
                seed = int(np.random.SeedSequence([self.seed, index]).generate_state(1, np.uint64)[0] >> 1)
                ovs.append(Override("perturbation.seed", "=", seed))
                out.append(Point(index, g, d, seed, tuple(ovs), params))
        return out

    def _draw(self, i: int, a: RandomAxis) -> list[Any]:
        rng = np.random.default_rng([self.seed, i] if a.seed is None else a.seed)
        n = self.samples
        if isinstance(a, UniformAxis):
            return rng.uniform(a.low, a.high, n).tolist()
        if isinstance(a, NormalAxis):
            return rng.normal(a.mean, a.std, n).tolist()
        if isinstance(a, LognormalAxis):
            return rng.lognormal(a.mean, a.sigma, n).tolist()
        return [a.values[j] for j in rng.integers(0, len(a.values), n)]


_OPS = {"set": "=", "scale": "*=", "add": "+="}


def _label(axis: _Axis) -> str:
    key = "=".join(axis.key)
    return {"scale": f"{key} (x)", "add": f"{key} (+)"}.get(axis.op, key)


_AXIS_MODELS: dict[str, type[_Axis]] = {
    "grid": GridAxis,
    "uniform": UniformAxis,
    "normal": NormalAxis,
    "lognormal": LognormalAxis,
    "choice": ChoiceAxis,
}


def _first_error(exc: ValidationError, prefix: str) -> str:
    # A misspelt key is the cause of the "missing" error that comes with it: report it first.
    err = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
    loc = ".".join(str(p) for p in (prefix, *err["loc"]) if p != "")
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "missing":
        msg = "required key is missing"
    return f"{loc}: {msg}" if loc else msg


def is_sweep_document(data: dict[str, Any]) -> bool:
    return isinstance(data.get("sweep"), dict)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; every problem is one :class:`ConfigError` line."""
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.config.experiment import read_document

    p = Path(path)
    data, text = read_document(p)
    if not is_sweep_document(data):
        raise ConfigError(
            f"{p}: not a sweep file (it has no [sweep] table; an experiment runs with `ffotsmc run`)"
        )
    try:
        doc = SweepFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{p}: {_first_error(exc, '')}") from None
    except ValueError as exc:
        raise ConfigError(f"{p}: sweep.variants: {exc}") from None
    grid: list[GridAxis] = []
    random: list[RandomAxis] = []
    for i, raw in enumerate(doc.axis):
        kind = _axis_kind(raw)
        model = _AXIS_MODELS.get(kind)
        if model is None:
            raise ConfigError(
                f"{p}: axis[{i}].distribution: unknown {kind!r}; "
                "expected uniform, normal, lognormal or choice"
            )
        try:
            axis = model.model_validate(raw)
        except ValidationError as exc:
            raise ConfigError(f"{p}: {_first_error(exc, f'axis[{i}]')}") from None
        except ConfigError as exc:
            raise ConfigError(f"{p}: axis[{i}].key: {exc}") from None
        (grid if isinstance(axis, GridAxis) else random).append(axis)  # type: ignore[arg-type]
        if axis.op != "set":
            vals = axis.values if isinstance(axis, (GridAxis, ChoiceAxis)) else []
            if any(not isinstance(v, (int, float)) or isinstance(v, bool) for v in vals):
                raise ConfigError(f"{p}: axis[{i}]: op = {axis.op!r} needs numbers, given {vals}")
    keys = [k for a in (*grid, *random) for k in a.key]
    for i, k in enumerate([*keys, *doc.set]):
        where = "set" if i >= len(keys) else "axis"
        owner = RUNNER_KEYS.get(k.split("[", 1)[0])
        if owner is not None:
            raise ConfigError(f"{p}: {where}: {k} is set by the sweep itself ({owner}); it cannot be swept")
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f"{p}: axis: {dup[0]} is swept by more than one axis")
    s = doc.sweep
    if random and s.samples is None:
        raise ConfigError(f"{p}: sweep.samples: random axes need a number of draws (samples = N)")
    if not random and s.samples not in (None, 1):
        raise ConfigError(f"{p}: sweep.samples: {s.samples} draws but no random axis to draw")
    samples = s.samples or 1
    try:
        fixed = [Override(check_key(k), "=", v) for k, v in doc.set.items()]
    except ConfigError as exc:
        raise ConfigError(f"{p}: set: {exc}") from None
    base = resolve_config(s.base) if not (p.parent / s.base).exists() else (p.parent / s.base)
    if not base.exists():
        raise ConfigError(f"{p}: sweep.base: config not found: {s.base}")
    sweep = Sweep(
        path=p,
        text=text,
        name=s.name,
        description=s.description,
        base=base.resolve(),
        # Columns in the paper's order (Table 2), whatever order the file lists them in.
        variants=list(PAPER_ORDER) if s.variants == "all" else in_paper_order(s.variants),
        samples=samples,
        seed=s.seed,
        fixed=fixed,
        grid=grid,
        random=random,
        metrics=list(s.metrics),
    )
    if sweep.n_points > MAX_POINTS:
        raise ConfigError(f"{p}: {sweep.n_points} points; at most {MAX_POINTS}")
    return sweep


def check_sweep(sweep: Sweep, on_point: Callable[[int], None] | None = None) -> str:
    """Validate the base config at every point before anything runs (one line on failure).

    Returns the plant type. A wall-clock (hardware) plant is refused: a sweep runs
    hundreds of experiments, in parallel, which one real arm cannot do.
    ``on_point(i)`` is called after the i-th point is validated (progress).
    """
    from ffotsmc_cli.config.experiment import load_experiment
    from ffotsmc_cli.plants.base import plant_class
    from ffotsmc_cli.run.controllers import make_controller, resolve
    from ffotsmc_cli.run.setup import make_trajectory

    plant_type = ""
    for i, point in enumerate(sweep.points()):
        try:
            exp, _ = load_experiment(sweep.base, point.overrides)
            make_trajectory(exp)
            # the file's spelling of each name, as the base config can build it
            sweep.variants[:] = in_paper_order(resolve(exp, v)[1] for v in sweep.variants)
            for v in sweep.variants:
                make_controller(exp, v)
        except ConfigError as exc:
            where = ", ".join(f"{k} = {v!r}" for k, v in point.params.items()) or "the base"
            raise ConfigError(f"{sweep.path}: at point {point.index} ({where}): {exc}") from None
        plant_type = exp.plant.type
        try:
            if plant_class(plant_type).clock == "wall":
                raise ConfigError(
                    f"{sweep.path}: sweep.base: a hardware plant ({plant_type!r}) cannot be swept"
                )
        except ValueError as exc:
            raise ConfigError(f"{sweep.path}: plant.type: {exc}") from None
        if on_point is not None:
            on_point(i)
    return plant_type
