"""The experiment file: pydantic models of the TOML config (``extra="forbid"``).

Every key, its unit and its default are documented in ``docs/config.md``. Paths
inside a config are relative to the config file. Per-joint values are lists of
length n_joints; a single number (or a one-element list) broadcasts to every joint.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from pathlib import Path
from collections.abc import Sequence
from typing import Annotated, Any, Literal, get_args

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ffotsmc_cli.components import component_class
from ffotsmc_cli.config.types import (
    MAX_CONFIG_BYTES,
    ConfigError,
    check_len as _check_len,
    per_joint as per_joint,  # re-exported: build.py uses config.per_joint
    FloatList,
    NonNegativeList,
    PositiveList,
    UnitIntervalList,
    _Model,
    read_regular_text,
)
from ffotsmc_cli.control.controller import CUSTOM, VARIANTS, Orders, canonical_variant


class RunConfig(_Model):
    """[run]: timing of the experiment."""

    sample_time_s: float = Field(0.002, gt=0, le=1.0)
    #: Length of the run. Default: the trajectory's own duration, else 5 s.
    duration_s: float | None = Field(None, gt=0)


# --- plants ---------------------------------------------------------------------


class SineDisturbance(_Model):
    kind: Literal["sine"]
    amplitude: float = Field(description="N m")
    frequency_rad_s: float = Field(ge=0, le=1e6)
    phase_rad: float = 0.0


class ConstantDisturbance(_Model):
    kind: Literal["constant"]
    value: float


class StepDisturbance(_Model):
    kind: Literal["step"]
    value: float
    time_s: float = Field(ge=0)


class NoDisturbance(_Model):
    kind: Literal["none"]


Disturbance = Annotated[
    SineDisturbance | ConstantDisturbance | StepDisturbance | NoDisturbance,
    Field(discriminator="kind"),
]


class SisoPlantConfig(_Model):
    """[plant] type = "siso": eq. (36), m x'' + c x' = tau + d(t)."""

    type: Literal["siso"]
    m: float = Field(6.7, gt=0, description="kg m^2")
    c: float = Field(2400.0, ge=0, description="kg m^2 / s")
    x0: float = 0.0
    v0: float = 0.0
    substeps: int = Field(5, ge=1, le=10_000)
    disturbance: Disturbance = Field(default_factory=lambda: NoDisturbance(kind="none"))

    @property
    def n_joints(self) -> int:
        return 1


from ffotsmc_cli.config.can import CanPlantConfig  # noqa: E402
from ffotsmc_cli.config.perturbation import PerturbationConfig  # noqa: E402
from ffotsmc_cli.config.pybullet import PyBulletPlantConfig  # noqa: E402
from ffotsmc_cli.config.mujoco import MuJoCoPlantConfig  # noqa: E402
from ffotsmc_cli.config.trajectory import (  # noqa: E402, F401 - re-exported
    ConstantTrajectory,
    CsvTrajectoryConfig,
    SineTrajectory,
    TrajectoryConfig,
    WaypointTrajectoryConfig,
)

#: The plant types whose config models live here; any other type names a plug-in plant.
BUILTIN_PLANTS = ("siso", "pybullet", "mujoco", "can")


def _plant_tag(v: Any) -> str | None:
    t = v.get("type") if isinstance(v, dict) else getattr(v, "type", None)
    if t is None:
        return None
    return t if t in BUILTIN_PLANTS else "plugin"


def _plugin_table(kind: str, v: Any, info: ValidationInfo) -> Any:
    """A plug-in plant's or controller's table (``kind``: "plant", "controller"), validated
    by the model its class declares (``components.py``)."""
    if not isinstance(v, dict):
        return v  # already a validated model (a copy of an Experiment)
    try:
        cls = component_class(kind, str(v["type"]))
    except ValueError as exc:
        raise ValueError(f"{kind}.type: {exc}") from None
    model = cls.config_model
    if model is None:
        raise ValueError(f"{kind}.type: {cls.__module__}.{cls.__qualname__} declares no config_model")
    try:
        return model.model_validate(v, context=info.context)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in (kind, *err["loc"]))
        raise ValueError(f"{loc}: {err['msg']} (given: {err.get('input')!r})") from None


def _plugin_plant(v: Any, info: ValidationInfo) -> Any:
    """A plug-in plant's table (:func:`_plugin_table`); its model gives ``n_joints``."""
    cfg = _plugin_table("plant", v, info)
    if not isinstance(getattr(cfg, "n_joints", None), int):
        raise ValueError(f"plant: {type(cfg).__qualname__} must give n_joints (an int)")
    return cfg


PlantConfig = Annotated[
    Annotated[SisoPlantConfig, Tag("siso")]
    | Annotated[PyBulletPlantConfig, Tag("pybullet")]
    | Annotated[MuJoCoPlantConfig, Tag("mujoco")]
    | Annotated[CanPlantConfig, Tag("can")]
    | Annotated[Any, BeforeValidator(_plugin_plant), Tag("plugin")],
    Discriminator(
        _plant_tag, custom_error_type="union_tag_not_found", custom_error_context={"discriminator": "type"}
    ),
]


# --- controller -----------------------------------------------------------------


class OrdersConfig(_Model):
    """Fractional orders and exponents of (18), (27); each in (0, 1]."""

    beta: UnitIntervalList
    alpha: UnitIntervalList
    r1: UnitIntervalList
    r2: UnitIntervalList


class PIDConfig(_Model):
    """[controller.pid]: the PID baseline's gains (``control/pid.py``); unset Kp, Kd, Ki
    follow the rule Kp = Mo wc^2, Kd = 2 zeta Mo wc, Ki = integral_ratio wc Kp."""

    bandwidth_rad_s: PositiveList = Field(default_factory=lambda: [20.0])
    damping: PositiveList = Field(default_factory=lambda: [1.0])
    integral_ratio: NonNegativeList = Field(default_factory=lambda: [0.1])
    kp: NonNegativeList | None = None
    kd: NonNegativeList | None = None
    ki: NonNegativeList | None = None


class ADRCConfig(_Model):
    """[controller.adrc]: the linear ADRC baseline (``control/adrc.py``): controller
    bandwidth wc and observer bandwidth wo = observer_factor wc."""

    bandwidth_rad_s: PositiveList = Field(default_factory=lambda: [20.0])
    observer_factor: PositiveList = Field(default_factory=lambda: [5.0])


#: ``controller.type`` values whose table is :class:`ControllerConfig`; any other names a
#: plug-in controller (``control/base.py``).
BUILTIN_CONTROLLERS = ("smc-spo", "pid", "adrc")
#: The labels of the baselines, as ``--variants`` and ``[sweep] variants`` take them.
BASELINES = {"PID": "pid", "ADRC": "adrc"}

_ORDERS_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,39}$")


class ControllerConfig(_Model):
    """[controller]: the built-in controllers' table. ``type`` = "smc-spo" (the default):
    the law (18), (27), (14) of the paper, one of its variants; "pid" or "adrc": a
    baseline. Mo, Co and torque_limit are shared by all; the sliding-mode gains are
    needed for that family's variants only."""

    model_config = ConfigDict(
        extra="forbid", allow_inf_nan=False, frozen=True, populate_by_name=True, strict=True
    )

    type: Literal["smc-spo", "pid", "adrc"] = "smc-spo"
    variant: str = "FFOTSMCSPO"
    lambda1: PositiveList | None = None
    eta: PositiveList | None = None
    k1: PositiveList | None = None
    k2: PositiveList | None = None
    k3: NonNegativeList | None = None
    Mo: PositiveList
    Co: NonNegativeList
    torque_limit: PositiveList | None = None
    memory: int = Field(50, ge=1, le=100_000)
    #: Per-variant (beta, alpha, r1, r2) replacing Table 1 for that variant, or a variant
    #: of one's own under any name (``[controller.orders.NAME]``); "custom" needs one.
    orders: dict[str, OrdersConfig] = Field(default_factory=dict)
    pid: PIDConfig = Field(default_factory=PIDConfig)
    adrc: ADRCConfig = Field(default_factory=ADRCConfig)

    @field_validator("orders")
    @classmethod
    def _orders_keys(cls, v: dict[str, OrdersConfig]) -> dict[str, OrdersConfig]:
        out = {}
        for k, o in v.items():
            try:
                k = canonical_variant(k)
            except ValueError:
                if not _ORDERS_NAME.match(k) or k.upper() in BASELINES:
                    raise ValueError(
                        f"controller.orders: {k!r} is no name for a variant (a letter, then up to 39 "
                        "letters, digits, '_' or '-'; not PID or ADRC)"
                    ) from None
            out[k] = o
        return out

    @model_validator(mode="after")
    def _variant(self) -> ControllerConfig:
        try:
            v = canonical_variant(self.variant, self.orders)
        except ValueError as exc:
            hint, name = "", self.variant.strip()
            if name.upper() in BASELINES:
                hint = f'; for the {name.upper()} baseline set controller.type = "{name.lower()}"'
            raise ValueError(f"controller.variant: {exc}{hint}") from None
        if v != self.variant:
            object.__setattr__(self, "variant", v)
        if self.type == "smc-spo":
            missing = [k for k in SMC_GAINS if getattr(self, k) is None]
            if missing:
                raise ValueError(f"controller.{missing[0]}: required key is missing")
        return self

    @property
    def label(self) -> str:
        """The name of this table's own controller: its variant, or "PID" / "ADRC"."""
        return self.variant if self.type == "smc-spo" else {"pid": "PID", "adrc": "ADRC"}[self.type]

    def has_smc_gains(self) -> bool:
        return all(getattr(self, k) is not None for k in SMC_GAINS)

    def orders_for(self, variant: str) -> Orders:
        variant = canonical_variant(variant, self.orders)
        if variant in self.orders:
            o = self.orders[variant]
            return Orders(tuple(o.beta), tuple(o.alpha), tuple(o.r1), tuple(o.r2))
        if variant == CUSTOM:
            raise ConfigError("controller.orders.custom: variant 'custom' needs beta, alpha, r1 and r2")
        return VARIANTS[variant]


#: The sliding-mode family's gains, required when it runs.
SMC_GAINS = ("lambda1", "eta", "k1", "k2", "k3")


def _controller_tag(v: Any) -> str:
    t = v.get("type", "smc-spo") if isinstance(v, dict) else getattr(v, "type", "smc-spo")
    return "builtin" if t in BUILTIN_CONTROLLERS else "plugin"


def _plugin_controller(v: Any, info: ValidationInfo) -> Any:
    """A plug-in controller's table (:func:`_plugin_table`)."""
    return _plugin_table("controller", v, info)


ControllerTable = Annotated[
    Annotated[ControllerConfig, Tag("builtin")]
    | Annotated[Any, BeforeValidator(_plugin_controller), Tag("plugin")],
    Discriminator(_controller_tag),
]


class ObserverConfig(_Model):
    """[observer]: SPO (16) gains; unset g1, g2 follow the design rule of (17)."""

    #: false: the SPO ablation. The observer runs as (16) with psi^ held at 0 (its
    #: correction gain L_3 = 0), so (27) compensates no perturbation; everything else,
    #: x^1 and x^2 included, follows the same equations (control/observer.py).
    enabled: bool = True
    eps: PositiveList = Field(default_factory=lambda: [1e-3])
    g1: PositiveList | None = None
    g2: PositiveList | None = None


#: Default of ``[limits] tracking_error_max`` (rad, or m for a prismatic joint): 0.5 rad
#: (28.6 deg) is some ten times the largest error any shipped run reaches (SISO from
#: 1.26 rad/s: 0.034 rad); a controller that is that far off is not tracking.
DEFAULT_TRACKING_ERROR_MAX = 0.5


class LimitsTable(_Model):
    """[limits]: what a run must stay inside, per joint (rad, rad/s, rad/s^2; m for prismatic).

    ``tracking_error_max`` ends a simulated run as "diverged" when |e| exceeds it;
    the position limits (intersected with the plant's own joint limits) end it
    when x leaves them, and with the velocity and acceleration limits they are
    checked against every sample of the reference before the run (and by
    ``validate``). Unset limits: only the plant's.
    """

    tracking_error_max: PositiveList = Field(default_factory=lambda: [DEFAULT_TRACKING_ERROR_MAX])
    position_min: FloatList | None = None
    position_max: FloatList | None = None
    velocity_max: PositiveList | None = None
    acceleration_max: PositiveList | None = None

    @model_validator(mode="after")
    def _order(self) -> LimitsTable:
        lo, hi = self.position_min, self.position_max
        if lo is not None and hi is not None:
            m = max(len(lo), len(hi))
            bad = [j + 1 for j in range(m) if not lo[j % len(lo)] < hi[j % len(hi)]]
            if bad:
                raise ValueError(f"limits.position_min must be below limits.position_max (joints {bad})")
        return self


class LogConfig(_Model):
    """[log]: where the MCAP file goes (relative paths: to the working directory)."""

    dir: str = "logs"
    chunk_size_bytes: int = Field(256 * 1024, ge=4096, le=64 * 1024 * 1024)

    @field_validator("dir")
    @classmethod
    def _dir_name(cls, v: str) -> str:
        from ffotsmc_cli.files import path_problem

        problem = path_problem(v)
        if problem is not None:
            raise ValueError(problem)
        return v


class Experiment(_Model):
    """A whole experiment file."""

    # At most 128 characters: the log's file name adds a time stamp to it, and file
    # systems take names of at most 255 bytes.
    name: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._-]+$")
    description: str = ""
    run: RunConfig = Field(default_factory=RunConfig)
    plant: PlantConfig
    trajectory: TrajectoryConfig = Field(default_factory=lambda: ConstantTrajectory(type="constant"))
    controller: ControllerTable
    observer: ObserverConfig = Field(default_factory=ObserverConfig)
    perturbation: PerturbationConfig = Field(default_factory=PerturbationConfig)
    limits: LimitsTable = Field(default_factory=LimitsTable)
    log: LogConfig = Field(default_factory=LogConfig)

    @property
    def n_joints(self) -> int:
        return self.plant.n_joints

    @model_validator(mode="after")
    def _run_length_and_integration(self) -> Experiment:
        h, d = self.run.sample_time_s, self.run.duration_s
        if d is not None and not h <= d <= 1e7 * h:
            raise ValueError(
                f"run.duration_s: must lie between one sample ({h} s) and 1e7 samples "
                f"({1e7 * h:g} s), given: {d}"
            )
        p = self.plant
        if isinstance(p, SisoPlantConfig) and p.c > 0:
            # RK4 is stable on the real axis up to lambda dt = 2.785; keep a margin.
            need = math.ceil(p.c / p.m * h / 2.5)
            if p.substeps < need:
                raise ValueError(
                    f"plant.substeps: RK4 would be unstable for c/m = {p.c / p.m:.4g} 1/s at "
                    f"h = {h} s; use substeps >= {need}, given: {p.substeps}"
                )
        return self

    @model_validator(mode="after")
    def _per_joint_lengths(self) -> Experiment:
        n = self.n_joints
        sections = {
            "controller": self.controller if isinstance(self.controller, ControllerConfig) else (),
            "observer": self.observer,
            "trajectory": self.trajectory,
            "perturbation": self.perturbation,
            "perturbation.external_torque": self.perturbation.external_torque,
            "limits": self.limits,
        }
        for sec_name, sec in sections.items():
            for fname, value in sec:
                if isinstance(value, list) and value and isinstance(value[0], float):
                    _check_len(f"{sec_name}.{fname}", value, n)
        c = self.controller
        if not isinstance(c, ControllerConfig):
            return self  # a plug-in's table: its own model checks it
        for sub in ("pid", "adrc"):
            for fname, value in getattr(c, sub):
                if isinstance(value, list) and value and isinstance(value[0], float):
                    _check_len(f"controller.{sub}.{fname}", value, n)
        for vname, o in c.orders.items():
            for fname, value in o:
                _check_len(f"controller.orders.{vname}.{fname}", value, n)
        if c.type == "smc-spo" and c.variant == CUSTOM and CUSTOM not in c.orders:
            raise ValueError(
                "controller.orders.custom: variant 'custom' needs a [controller.orders.custom] "
                "table with beta, alpha, r1, r2"
            )
        return self


# --- loading --------------------------------------------------------------------


#: The tags of the unions whose tag is not the table's own ``type`` (``ControllerTable``).
_UNION_TAGS = ("builtin", "plugin")


def _user_loc(loc: tuple, data: Any) -> str:
    """Dotted path as the user wrote it: drop the tags pydantic inserts for
    discriminated unions (plant.siso.m -> plant.m) and validator names."""
    parts: list[str] = []
    node = data
    for p in loc:
        if (
            isinstance(node, dict)
            and p not in node
            and (p in _UNION_TAGS or any(node.get(tag) == p for tag in ("type", "kind")))
        ):
            continue  # a union tag, not a key
        if isinstance(p, str) and p.startswith("function-"):
            continue
        if isinstance(p, int) and not isinstance(node, list):
            continue  # a scalar the user wrote, broadcast to a list by the model
        if isinstance(p, int):
            parts[-1:] = [f"{parts[-1]}[{p}]"] if parts else [f"[{p}]"]
        else:
            parts.append(str(p))
        if isinstance(node, dict):
            node = node.get(p)
        elif isinstance(node, list) and isinstance(p, int) and p < len(node):
            node = node[p]
        else:
            node = None
    return ".".join(parts)


def _format_error(err: dict[str, Any], data: Any = None) -> str:
    loc = _user_loc(err["loc"], data)
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    typ = err["type"]
    if typ == "extra_forbidden":
        return f"{loc}: unknown key"
    if typ == "missing":
        return f"{loc}: required key is missing"
    if typ == "union_tag_invalid":
        ctx = err.get("ctx", {})
        key = ctx.get("discriminator", "type").strip("'")
        return f"{loc}.{key}: unknown value {ctx.get('tag')!r}; expected one of {ctx.get('expected_tags')}"
    if typ == "union_tag_not_found":
        ctx = err.get("ctx", {})
        return f"{loc}: the key {ctx.get('discriminator', 'type')} is missing"
    if typ == "value_error" and (not loc or msg.startswith(loc.split(".")[0] + ".")):
        return msg  # our own model-level messages already name the field
    given = err.get("input")
    if isinstance(given, float) and not math.isfinite(given):
        given = str(given)
    return f"{loc}: {msg} (given: {given!r})"


def _models_in(annotation: Any) -> set[type[BaseModel]]:
    """The pydantic models an annotation holds (through Optional, list, dict, Annotated, unions)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return {annotation}
    out: set[type[BaseModel]] = set()
    for arg in get_args(annotation):
        out |= _models_in(arg)
    return out


def _known_keys(loc: tuple) -> list[str]:
    """The keys (field names and aliases) of the table at ``loc[:-1]``, walking the models
    from :class:`Experiment`; a part that is no field (a union tag, a dict key, a list
    index) keeps the models it was found in."""
    models: set[type[BaseModel]] = {Experiment}
    for part in loc[:-1]:
        nxt: set[type[BaseModel]] = set()
        for m in models:
            f = m.model_fields.get(part) if isinstance(part, str) else None
            nxt |= _models_in(f.annotation) if f is not None else {m}
        models = nxt
    return sorted({k for m in models for n, f in m.model_fields.items() for k in (n, f.alias) if k})


def _misspelt(errors: list[dict[str, Any]]) -> tuple[list[tuple[dict[str, Any], str]], set[tuple]]:
    """Unknown keys close to a key of their table ("did you mean"), and the "missing"
    errors they explain (the key the user meant to give)."""
    missing = {tuple(e["loc"]) for e in errors if e["type"] == "missing"}
    found, explained = [], set()
    for e in errors:
        if e["type"] != "extra_forbidden" or not isinstance(e["loc"][-1], str):
            continue
        loc = tuple(e["loc"])
        siblings = [m[-1] for m in missing if m[:-1] == loc[:-1] and isinstance(m[-1], str)]
        match = difflib.get_close_matches(loc[-1], siblings, n=1) or difflib.get_close_matches(
            loc[-1], _known_keys(loc), n=1
        )
        if match:
            found.append((e, match[0]))
            explained.add((*loc[:-1], match[0]))
    return found, explained


def format_validation_error(exc: ValidationError, data: Any = None) -> str:
    """The first error as one line (a misspelt key first, with the key it resembles), and
    how many more there are."""
    errors = exc.errors()
    misspelt, explained = _misspelt(errors)
    if misspelt:
        err, match = misspelt[0]
        first = f"{_user_loc(err['loc'], data)}: unknown key, did you mean {match}?"
        rest = [e for e in errors if e is not err and tuple(e["loc"]) not in explained]
    else:
        first, rest = _format_error(errors[0], data), errors[1:]
    if rest:
        first += f" [and {len(rest)} more error(s)]"
    return first


def parse_experiment(
    data: dict[str, Any], source: str = "<config>", base_dir: Path | None = None
) -> Experiment:
    """Validate a parsed TOML document. ``base_dir`` resolves relative paths inside
    it (validators read it from the pydantic context as ``info.context["base_dir"]``)."""
    try:
        return Experiment.model_validate(data, context={"base_dir": base_dir or Path.cwd()})
    except ValidationError as exc:
        raise ConfigError(f"{source}: {format_validation_error(exc, data)}") from None


def read_document(path: str | Path) -> tuple[dict[str, Any], str]:
    """Read and parse a TOML file; return the document and its text (ConfigError, one line)."""
    p = Path(path)
    text = read_regular_text(p, "config", MAX_CONFIG_BYTES)
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: not valid TOML: tables or arrays nested too deep") from None
    except ValueError as exc:  # e.g. an integer beyond Python's 4300-digit limit
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def load_experiment(path: str | Path, overrides: Sequence[Any] = ()) -> tuple[Experiment, str]:
    """Load and validate a TOML experiment; return it and the file's text.

    ``overrides`` (``config.overrides.Override``, from ``--set``) are applied to the
    document before validation; the text returned is then the effective config
    (what the log attaches). Raises :class:`ConfigError` with a one-line message
    for any problem.
    """
    from ffotsmc_cli.config.overrides import effective_text

    p = Path(path)
    data, text = read_document(p)
    if isinstance(data.get("sweep"), dict):
        raise ConfigError(f"{p}: is a sweep file, not an experiment; run it with `ffotsmc sweep {p}`")
    if overrides:
        data = overridden(data, overrides, p)
        text = effective_text(data, overrides, str(p))
    exp = parse_experiment(data, str(p), p.resolve().parent)
    return exp, text


def overridden(data: dict[str, Any], overrides: Sequence[Any], path: str | Path) -> dict[str, Any]:
    """The parsed document of the config file ``path`` with ``overrides`` applied as
    :func:`load_experiment` applies them (``KEY*=F`` on a key the file leaves out scales
    the model's default)."""
    from ffotsmc_cli.config.overrides import apply_overrides

    p = Path(path)
    return apply_overrides(data, overrides, _default_resolver(str(p), p.resolve().parent))


def _default_resolver(source: str, base_dir: Path):  # noqa: ANN202
    """For ``KEY*=F`` on a key the file leaves out: its value in the validated document
    (the model's default), as plain TOML data; None where there is none."""

    def resolve(data: dict[str, Any], path: list[str]) -> Any:
        node: Any = parse_experiment(data, source, base_dir)
        for part in path:
            node = getattr(node, part, None)
            if node is None:
                return None
        if isinstance(node, (int, float, list)) and not isinstance(node, bool):
            return list(node) if isinstance(node, list) else node
        return None

    return resolve
