"""Shared building blocks of the config models (see ``config.py``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo


class ConfigError(ValueError):
    """A config that cannot be used; the message is one line for the user."""


#: Largest experiment or waypoint file read (the shipped ones are a few KiB).
MAX_CONFIG_BYTES = 1024 * 1024
#: Largest CSV trajectory read: 7 joints x 3 signals x 18 digits is ~400 bytes a
#: row, so 256 MiB holds some 600,000 samples, 20 minutes at 2 ms.
MAX_CSV_BYTES = 256 * 1024 * 1024


def read_regular_text(path: Path, what: str, limit: int) -> str:
    """The text of a regular file of at most ``limit`` bytes, or one ConfigError line
    (a FIFO, device or socket is refused before it is read: ``files.open_regular``)."""
    from ffotsmc_cli.files import open_regular

    fh, size = open_regular(path, what, ConfigError, open_failed=f"cannot read {what}")
    with fh:
        if size > limit:
            raise ConfigError(f"{path}: {what} file of {size} bytes; at most {limit} bytes are read")
        try:
            raw = fh.read(limit + 1)
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if len(raw) > limit:
        raise ConfigError(f"{path}: {what} file grew beyond {limit} bytes while being read")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: cannot read {what}: not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from None


def _listify(v: Any) -> Any:
    if isinstance(v, (int, float)):
        return [v]  # a bool too: the strict element type then rejects it as "not a number"
    return v


class _Model(BaseModel):
    """Unknown keys are errors; no NaN or inf; strict types (``true`` is not a number,
    ``"yes"`` not a boolean, ``"1.5"`` not a float; an integer is a float)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)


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
    from ffotsmc_cli.files import path_problem

    problem = path_problem(value)
    if problem is not None:
        raise ValueError(problem)
    if value.startswith(BUILTIN):
        from ffotsmc_cli.config.builtin import data_root

        return str((data_root() / value[len(BUILTIN) :]).resolve())
    base = (info.context or {}).get("base_dir") or Path.cwd()
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (Path(base) / p).resolve())


def existing_file(value: str, info: ValidationInfo, what: str, max_bytes: int | None = None) -> str:
    """A config path resolved like :func:`resolve_path` that must name a regular file
    (of at most ``max_bytes``, if given)."""
    path = resolve_path(value, info)
    if not Path(path).exists():
        raise ValueError(f"{what} not found: {path}")
    if not Path(path).is_file():
        raise ValueError(f"{what} {path} is not a regular file (a directory, device, FIFO or socket)")
    if max_bytes is not None and Path(path).stat().st_size > max_bytes:
        raise ValueError(f"{what} {path} has {Path(path).stat().st_size} bytes; at most {max_bytes} are read")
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
