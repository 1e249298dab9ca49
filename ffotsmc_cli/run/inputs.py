"""The files a run reads, attached to its log, and a rerun from the log alone.

A config names files: a trajectory (waypoint TOML or CSV), a DBC, a URDF. A log
that holds only the config text cannot reproduce its run once such a file has
changed or moved, so every file a run reads is attached to its log as
``input/<key>/<file name>`` (a URDF inside the pybullet_data package excepted:
it is part of the install), and the run metadata's ``inputs`` maps each dotted
key to its attachment, original path and SHA-256.

``ffotsmc run --from-log LOG`` takes the log's effective config, points every
input key at the original file if it is still there with the same SHA-256, or
else at the attached copy (written to a folder of its own), and reruns the
logged variant. A simulated run is deterministic, so the rerun's MAE is the
original's bit for bit (tests/test_inputs.py).
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from ffotsmc_cli.config.overrides import Override, apply_overrides
from ffotsmc_cli.config.types import ConfigError

#: Names of config fields that hold the path of a file the run reads.
PATH_FIELDS = ("file", "urdf", "dbc")
#: Largest input file attached (bytes); a larger one is named in the metadata only.
MAX_ATTACHMENT = 32 * 1024 * 1024
INPUT_PREFIX = "input/"


def input_files(exp: BaseModel) -> dict[str, Path]:
    """Dotted config key -> the file it names, for every file field of the experiment."""
    out: dict[str, Path] = {}

    def walk(model: Any, prefix: str) -> None:
        if isinstance(model, BaseModel):
            for name in type(model).model_fields:
                value = getattr(model, name)
                key = f"{prefix}{name}"
                if name in PATH_FIELDS and isinstance(value, str) and Path(value).is_file():
                    out[key] = Path(value)
                else:
                    walk(value, key + ".")

    walk(exp, "")
    return out


def _packaged(path: Path) -> bool:
    try:
        import pybullet_data

        return path.resolve().is_relative_to(Path(pybullet_data.getDataPath()).resolve())
    except ImportError:
        return False


def attachments_for(exp: BaseModel) -> tuple[list[tuple[str, str, bytes]], dict[str, dict[str, str]]]:
    """The attachments and the ``inputs`` metadata of a run of ``exp``."""
    atts: list[tuple[str, str, bytes]] = []
    meta: dict[str, dict[str, str]] = {}
    for key, path in input_files(exp).items():
        data = path.read_bytes()
        entry = {"path": str(path), "sha256": hashlib.sha256(data).hexdigest()}
        if len(data) <= MAX_ATTACHMENT and not _packaged(path):
            name = f"{INPUT_PREFIX}{key}/{path.name}"
            atts.append((name, _media_type(path), data))
            entry["attachment"] = name
        meta[key] = entry
    return atts, meta


def _media_type(path: Path) -> str:
    return {
        ".toml": "application/toml",
        ".csv": "text/csv",
        ".dbc": "text/plain",
        ".urdf": "application/xml",
        ".xml": "application/xml",
    }.get(path.suffix.lower(), "application/octet-stream")


def config_from_log(log: Any, folder: Path) -> tuple[dict[str, Any], list[str]]:
    """The logged config as a TOML document with every input key pointing at a file
    that has the logged content; the notes say which came from the attachment."""
    if log.config_text is None:
        raise ConfigError(f"{log.path}: the log holds no config (cut before its first record?)")
    try:
        data = tomllib.loads(log.config_text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{log.path}: its config.toml is not valid TOML: {exc}") from None
    try:
        inputs = json.loads(log.meta.get("inputs", "{}"))
    except json.JSONDecodeError:
        raise ConfigError(f"{log.path}: its 'inputs' metadata is not JSON") from None
    notes: list[str] = []
    overrides: list[Override] = []
    for key, entry in inputs.items():
        original = Path(str(entry.get("path", "")))
        sha = str(entry.get("sha256", ""))
        if original.is_file() and hashlib.sha256(original.read_bytes()).hexdigest() == sha:
            overrides.append(Override(key, "=", str(original)))
            continue
        name = entry.get("attachment")
        if name is None or name not in log.attachments:
            raise ConfigError(
                f"{log.path}: input {key} ({original}) has changed or is gone, and the log holds no copy"
            )
        target = folder / key / Path(name).name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(log.attachments[name])
        overrides.append(Override(key, "=", str(target)))
        notes.append(f"{key}: the log's copy ({original} has changed or is gone)")
    return apply_overrides(data, overrides), notes
