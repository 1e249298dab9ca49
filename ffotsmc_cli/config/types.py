"""Shared building blocks of the config models (see ``config.py``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo


class ConfigError(ValueError):
    """A config that cannot be used; the message is one line for the user."""


def _listify(v: Any) -> Any:
    if isinstance(v, bool):
        return v  # let pydantic reject it as a number
    if isinstance(v, (int, float)):
        return [v]
    return v


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# A per-joint list; a scalar broadcasts. Element constraints via the inner type.
PositiveList = Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=1), BeforeValidator(_listify)]
NonNegativeList = Annotated[
    list[Annotated[float, Field(ge=0)]], Field(min_length=1), BeforeValidator(_listify)
]
FloatList = Annotated[list[float], Field(min_length=1), BeforeValidator(_listify)]
UnitIntervalList = Annotated[
    list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1), BeforeValidator(_listify)
]


#: Prefix naming a file shipped with ffotsmc (``builtin:trajectories/assembly.toml``),
#: so that a copied config still finds it.
BUILTIN = "builtin:"


def resolve_path(value: str, info: ValidationInfo) -> str:
    """A path from a config, made absolute relative to the config file's folder;
    ``builtin:<rel>`` names a file of the installed data (``configs/``, ``trajectories/``)."""
    if value.startswith(BUILTIN):
        from ffotsmc_cli.config.builtin import data_root

        return str((data_root() / value[len(BUILTIN) :]).resolve())
    base = (info.context or {}).get("base_dir") or Path.cwd()
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (Path(base) / p).resolve())


def existing_file(value: str, info: ValidationInfo, what: str) -> str:
    """A config path resolved like :func:`resolve_path` that must name a file."""
    path = resolve_path(value, info)
    if not Path(path).is_file():
        raise ValueError(f"{what} not found: {path}")
    return path


def check_len(path: str, value: list[float], n: int) -> None:
    """A per-joint list must hold 1 value (broadcast) or one per joint."""
    if len(value) not in (1, n):
        expected = "1 value" if n == 1 else f"1 or {n} values (one per joint)"
        raise ValueError(f"{path}: expected {expected}, got {len(value)}: {value}")


def per_joint(value: list[float] | None, n: int, default: float | None = None) -> list[float]:
    """Broadcast a validated per-joint list to length n."""
    if value is None:
        if default is None:
            raise ValueError("missing per-joint value")
        return [default] * n
    return list(value) * n if len(value) == 1 else list(value)
