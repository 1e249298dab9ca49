"""``--set KEY=VALUE``: change one key of a config without editing the file.

A key is a dotted path into the TOML document (``controller.lambda1``,
``plant.disturbance.amplitude``), optionally ending in an index into a list
(``controller.Mo[2]``). The value is written in TOML's own value syntax
(``5``, ``1e-3``, ``[10, 10, 10]``, ``"TSMCSPO"``, ``true``); a bare word that is
not a TOML value (``TSMCSPO``) is taken as a string, as a shell user would
expect. ``KEY*=FACTOR`` multiplies the value the config has (every element of a
list), which is how sweeps express "Mo error x0.5" or "friction +50 %";
``KEY+=OFFSET`` adds to it ("start 0.01 rad away from the reference").

Overrides are applied to the parsed document before validation, so an
overridden config is checked exactly like a file (an unknown key or a wrong
value is the same one-line error). The effective document is written back as
TOML (``tomli-w``) and attached to the log as ``config.toml``: a scalar the
user wrote stays a scalar, a list stays a list.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import tomli_w

from ffotsmc_cli.config.types import ConfigError

_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*(\.[A-Za-z_][A-Za-z0-9_-]*)*(\[\d+\])?$")
_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_.:/+-]*$")


@dataclass(frozen=True)
class Override:
    """One ``--set``: ``key`` (dotted, maybe ending in ``[i]``), ``op`` "=", "*=" or "+=", ``value``."""

    key: str
    op: str
    value: Any

    def __str__(self) -> str:
        return f"{self.key}{self.op}{_toml_value(self.value)}"

    @property
    def path(self) -> list[str]:
        return self.key.split("[", 1)[0].split(".")

    @property
    def index(self) -> int | None:
        m = re.search(r"\[(\d+)\]$", self.key)
        return int(m.group(1)) if m else None


def _toml_value(v: Any) -> str:
    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip().replace("\n", " ")


def parse_value(text: str) -> Any:
    """A TOML value, or a bare word as a string; ConfigError otherwise."""
    try:
        doc = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        if _BARE_WORD.match(text.strip()):
            return text.strip()
        raise ConfigError(f"not a TOML value: {_short(text)} (strings with spaces need quotes)") from None
    except RecursionError:
        raise ConfigError("not a TOML value: arrays or tables nested too deep") from None
    except ValueError as exc:  # an integer beyond Python's 4300-digit limit
        raise ConfigError(f"not a TOML value: {exc}") from None
    if len(doc) != 1:  # "5\nx = 1": a second key after a line break would be dropped
        raise ConfigError(f"not one TOML value: {_short(text)} (a line break starts another key)")
    return doc["v"]


def _short(text: str, limit: int = 60) -> str:
    shown = repr(text)
    return shown if len(shown) <= limit else shown[: limit - 4] + "...'"


def check_key(key: str) -> str:
    """``key`` if it is a dotted config key (optionally ending in ``[i]``); else one
    ConfigError line. Also for the keys of sweep axes and tuning spaces."""
    if not _KEY.match(key):
        raise ConfigError(f"{key!r} is not a dotted key (e.g. plant.disturbance.amplitude)")
    return key


def parse_override(spec: str) -> Override:
    """``KEY=VALUE``, ``KEY*=FACTOR`` or ``KEY+=OFFSET`` -> :class:`Override` (one-line ConfigError)."""
    if "=" not in spec:
        raise ConfigError(f"--set {_short(spec)}: expected KEY=VALUE (e.g. controller.lambda1=5)")
    key, value = spec.split("=", 1)
    op = "="
    if key.endswith(("*", "+")):
        key, op = key[:-1], key[-1] + "="
    key = key.strip()
    try:
        check_key(key)
    except ConfigError as exc:
        raise ConfigError(f"--set {_short(spec)}: {exc}") from None
    try:
        v = parse_value(value)
    except ConfigError as exc:
        raise ConfigError(f"--set {key}: {exc}") from None
    if op != "=" and not _is_number(v):
        raise ConfigError(f"--set {key}{op}: the operand must be a number, given {value!r}")
    return Override(key, op, v)


def parse_overrides(specs: Iterable[str]) -> list[Override]:
    return [parse_override(s) for s in specs]


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _combine(value: Any, operand: float, op: str, key: str) -> Any:
    """``value * operand`` or ``value + operand``, element-wise for a list of numbers."""
    f = (lambda x: x * operand) if op == "*=" else (lambda x: x + operand)
    if _is_number(value):
        return f(value)
    if isinstance(value, list) and value and all(_is_number(x) for x in value):
        return [f(x) for x in value]
    raise ConfigError(f"--set {key}{op}: {key} holds {value!r}, not a number or a list of numbers")


def apply_override(
    data: dict[str, Any], ov: Override, default: Callable[[list[str]], Any] | None = None
) -> None:
    """Apply one override to a parsed TOML document, in place.

    ``default(path)`` gives the value a key has when the file leaves it out (the
    model's default), so ``*=`` and ``+=`` work on keys the file does not write."""
    node: Any = data
    *parents, leaf = ov.path
    for i, part in enumerate(parents):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, dict):
            raise ConfigError(f"--set {ov.key}: {'.'.join(ov.path[: i + 1])} is a value, not a table")
        node = child
    if ov.op != "=" and leaf not in node:
        value = default(ov.path) if default is not None else None
        if value is None:
            raise ConfigError(
                f"--set {ov.key}{ov.op}: {'.'.join(ov.path)} is not in the config (nothing to change)"
            )
        node[leaf] = value
    idx = ov.index
    if idx is None:
        node[leaf] = _combine(node[leaf], ov.value, ov.op, ov.key) if ov.op != "=" else ov.value
        return
    seq = node.get(leaf)
    if not isinstance(seq, list):
        raise ConfigError(
            f"--set {ov.key}: {'.'.join(ov.path)} is {'missing' if seq is None else 'not a list'}; "
            "set the whole list instead"
        )
    if idx >= len(seq):
        raise ConfigError(f"--set {ov.key}: index {idx} is beyond the list's {len(seq)} elements")
    seq[idx] = _combine(seq[idx], ov.value, ov.op, ov.key) if ov.op != "=" else ov.value


def apply_overrides(
    data: dict[str, Any], overrides: Sequence[Override], default: Callable[[list[str]], Any] | None = None
) -> dict[str, Any]:
    """A deep copy of ``data`` with every override applied in order (``default``: see
    :func:`apply_override`; it is asked about the document as changed so far)."""
    out = copy.deepcopy(data)
    for ov in overrides:
        apply_override(out, ov, None if default is None else (lambda path, d=out: default(d, path)))
    return out


def effective_text(data: dict[str, Any], overrides: Sequence[Override], source: str) -> str:
    """The TOML of an overridden document, headed by where it came from."""
    head = [f"# Effective config: {source} with"]
    head += [f"#   --set {ov}" for ov in overrides]
    return "\n".join(head) + "\n" + tomli_w.dumps(data)
