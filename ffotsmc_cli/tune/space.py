"""The search space of a tuning: which config keys Optuna varies, and between which bounds.

A space file holds one ``[tune.space]`` table; each entry is a dotted key as
``--set`` takes it (shared, ``controller.k1``, which broadcasts to every joint, or
one joint, ``controller.k1[2]``) with its bounds::

    [tune.space]
    "controller.lambda1" = { low = 1.0, high = 100.0, log = true }
    "controller.k1[2]"   = { low = 1.0, high = 50.0 }
    "controller.eta"     = { low = 0.25, high = 4.0, log = true, scale = true }

``scale = true`` makes the parameter a factor on the config's own value (the
override ``KEY*=FACTOR``), which keeps a per-joint list's shape. Without a space,
:func:`default_space` tunes lambda1, eta, k1, k2 and k3 of eq. (27) by such a
factor, log-uniform in [1/10, 10] ("a decade either side of the config's gains");
for the PID and ADRC baselines, the numbers of their gain rules in the same way.

Every bound is checked against the base config before the first trial: a key the
config does not have, a value it would refuse, low >= high, or a log range with
low <= 0 is one :class:`ConfigError` line.
"""

from __future__ import annotations

from collections.abc import Sequence
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from ffotsmc_cli.config.overrides import Override, check_key
from ffotsmc_cli.config.types import ConfigError

#: The gains the default space tunes (each by a factor on the config's value): those of
#: eq. (27) for the sliding-mode family, the bandwidth rule's for the baselines.
DEFAULT_KEYS = ("lambda1", "eta", "k1", "k2", "k3")
BASELINE_KEYS = {
    "PID": ("pid.bandwidth_rad_s", "pid.damping", "pid.integral_ratio"),
    "ADRC": ("adrc.bandwidth_rad_s", "adrc.observer_factor"),
}
#: The default factor range: log-uniform over [1/DEFAULT_SPAN, DEFAULT_SPAN].
DEFAULT_SPAN = 10.0


@dataclass(frozen=True)
class Param:
    """One dimension: an override key, its bounds, log scale, and set or scale."""

    key: str
    low: float
    high: float
    log: bool = False
    scale: bool = False

    def override(self, value: float) -> Override:
        return Override(self.key, "*=" if self.scale else "=", float(value))

    def describe(self) -> str:
        kind = "factor on the config's value" if self.scale else "value"
        return f"{self.key}: {kind} in [{self.low:g}, {self.high:g}]{' (log)' if self.log else ''}"


class _Entry(BaseModel):
    # Strict: ``low = true`` is no bound (an integer is still a float).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    low: float
    high: float
    log: bool = False
    scale: bool = False


def parse_space(table: Any, source: str) -> list[Param]:
    """``[tune.space]`` as parsed TOML -> parameters; one ConfigError line for any problem."""
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"{source}: tune.space: expected a table of KEY = {{ low, high }} entries")
    params: list[Param] = []
    for key, raw in table.items():
        where = f'{source}: tune.space."{key}"' if "." in key else f"{source}: tune.space.{key}"
        try:
            check_key(key)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: expected {{ low = ..., high = ... }}, given {raw!r}")
        try:
            e = _Entry.model_validate(raw)
        except ValidationError as exc:
            err = exc.errors()[0]
            field = ".".join(str(p) for p in err["loc"])
            msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
            if err["type"] == "missing":
                msg = "required key is missing"
            raise ConfigError(f"{where}.{field}: {msg}") from None
        if not e.low < e.high:
            raise ConfigError(f"{where}: low must be below high, given low = {e.low:g}, high = {e.high:g}")
        if not math.isfinite(e.high - e.low):
            raise ConfigError(f"{where}: high - low overflows, given low = {e.low:g}, high = {e.high:g}")
        if e.log and e.low <= 0:
            raise ConfigError(f"{where}: a log range needs low > 0, given low = {e.low:g}")
        params.append(Param(key, e.low, e.high, e.log, e.scale))
    return params


def load_space(path: str | Path) -> list[Param]:
    """A space file (its ``[tune.space]`` table)."""
    from ffotsmc_cli.config.experiment import read_document

    p = Path(path)
    try:
        doc = read_document(p)[0]
    except ConfigError as exc:
        raise ConfigError(f"--space: {exc}") from None
    extra = sorted(set(doc) - {"tune"})
    if extra:
        raise ConfigError(f"{p}: {extra[0]}: unknown key (a space file holds a [tune.space] table)")
    tune = doc.get("tune")
    if not isinstance(tune, dict) or "space" not in tune:
        raise ConfigError(f"{p}: no [tune.space] table")
    extra = sorted(set(tune) - {"space"})
    if extra:
        raise ConfigError(f"{p}: tune.{extra[0]}: unknown key")
    return parse_space(tune["space"], str(p))


def default_space(controller_values: dict[str, Any], label: str = "") -> list[Param]:
    """The gains of controller ``label`` each by a factor in [1/10, 10], log-uniform
    (module docstring): lambda1, eta, k1, k2, k3 for a sliding-mode variant; for PID
    the bandwidth, damping and integral ratio of its rule, for ADRC the bandwidth and
    the observer factor (``control/pid.py``, ``control/adrc.py``; their defaults when
    the file leaves them out).

    A gain that is zero on every joint (k3 may be) cannot be scaled and is left out.
    """
    if label in BASELINE_KEYS:
        return [
            Param(f"controller.{k}", 1 / DEFAULT_SPAN, DEFAULT_SPAN, log=True, scale=True)
            for k in BASELINE_KEYS[label]
        ]
    out = []
    for key in DEFAULT_KEYS:
        v = controller_values.get(key)
        vals = v if isinstance(v, list) else [v]
        if any(isinstance(x, (int, float)) and x != 0 for x in vals):
            out.append(Param(f"controller.{key}", 1 / DEFAULT_SPAN, DEFAULT_SPAN, log=True, scale=True))
    return out


def check_space(params: Sequence[Param], base: Path, fixed: Sequence[Override], variant: str) -> None:
    """Every bound applied to the base config must give a config that validates and a
    controller that can be built (ConfigError naming the key and the bound)."""
    from ffotsmc_cli.config.experiment import load_experiment
    from ffotsmc_cli.run.controllers import make_controller

    keys = [p.key for p in params]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f"tune.space: {dup[0]} is given twice")
    for p in params:
        for bound, value in (("low", p.low), ("high", p.high)):
            others = [q.override(q.low) for q in params if q is not p]
            try:
                exp, _ = load_experiment(base, [*fixed, *others, p.override(value)])
                make_controller(exp, variant)
            except ConfigError as exc:
                text = str(exc).removeprefix(f"{base}: ")
                raise ConfigError(f"tune.space.{p.key} ({bound} = {value:g}): {text}") from None
