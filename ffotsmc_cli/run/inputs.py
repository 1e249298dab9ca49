"""The files a run reads, attached to its log, and a rerun from the log alone.

A config names files: a trajectory (waypoint TOML or CSV), a DBC, a URDF. A log
that holds only the config text cannot reproduce its run once such a file has
changed or moved, so every file a run reads is attached to its log as
``input/<key>/<file name>`` (a URDF inside the pybullet_data package excepted:
it is part of the install), and the run metadata's ``inputs`` maps each dotted
key to its attachment, original path and SHA-256.

``ffotsmc run --from-log LOG`` takes the log's effective config, points every
input key at the original file if it is still there with the same SHA-256, or
else at the attached copy (written to a new folder of its own, under a name
chosen here, never one from the log: :func:`config_from_log`), and reruns the
logged variant. A simulated run is deterministic, so the rerun's MAE is the
original's bit for bit (tests/test_inputs.py).
"""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from pathlib import Path, PurePosixPath
from typing import Any

from pydantic import BaseModel

from ffotsmc_cli.config.overrides import Override, apply_overrides
from ffotsmc_cli.config.types import MAX_CSV_BYTES, ConfigError
from ffotsmc_cli.files import open_regular, path_problem
from ffotsmc_cli.logs.integrity import MAX_ATTACHMENT

#: Names of config fields that hold the path of a file the run reads.
PATH_FIELDS = ("file", "urdf", "model", "dbc")
INPUT_PREFIX = "input/"
#: A key of the ``inputs`` metadata: a dotted config key ending in a file field.
_INPUT_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*\.(" + "|".join(PATH_FIELDS) + ")")
#: An extension kept on a restored copy.
_SUFFIX = re.compile(r"\.[A-Za-z0-9]{1,10}")


def input_files(exp: BaseModel) -> dict[str, Path]:
    """Dotted config key -> the file it names, for every file field of the experiment."""
    out: dict[str, Path] = {}

    def walk(model: Any, prefix: str) -> None:
        if isinstance(model, BaseModel):
            for name in type(model).model_fields:
                value = getattr(model, name)
                key = f"{prefix}{name}"
                if name == "urdf" and getattr(model, "model", None):
                    continue  # plant.model given: plant.urdf is only its unused default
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


def _input_key(log: Any, key: Any) -> str:
    """``key`` if it names a file field of a config (``trajectory.file``, ``plant.urdf`` ...);
    a log whose ``inputs`` names anything else is refused."""
    if not isinstance(key, str) or not _INPUT_KEY.fullmatch(key):
        raise ConfigError(
            f"{log.path}: its 'inputs' metadata names {str(key)[:60]!r}, not a file key of a config"
        )
    return key


def _same_file(path: Path, sha: str) -> bool:
    """Whether ``path`` is a regular file with SHA-256 ``sha`` (read without waiting: a
    FIFO or a device named by a log is not a match, and is never opened to block)."""
    try:
        fh, size = open_regular(path, "input", ConfigError)
    except ConfigError:
        return False
    if size > MAX_CSV_BYTES:  # larger than any input a config may name: not read at all
        fh.close()
        return False
    digest = hashlib.sha256()
    with fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest() == sha


def _suffix(*names: str) -> str:
    """The first plain file extension among ``names`` (the loaders tell a CSV trajectory
    from a TOML one by it), else none."""
    for name in names:
        suffix = PurePosixPath(name.replace("\\", "/")).suffix
        if _SUFFIX.fullmatch(suffix):
            return suffix
    return ""


def config_from_log(log: Any, folder: Path) -> tuple[dict[str, Any], list[str]]:
    """The logged config as a TOML document with every input key pointing at a file
    that has the logged content; the notes say which came from the attachment.

    A log is untrusted input: nothing in it chooses where a file is written. The
    attached copies are written into ``folder`` (the caller's own, new, folder)
    under names chosen here (``input-<i><extension>``), created exclusively, and
    only after every entry of the log's ``inputs`` has been checked, so a log that
    is refused writes nothing."""
    if log.config_text is None:
        raise ConfigError(f"{log.path}: the log holds no config (cut before its first record?)")
    try:
        data = tomllib.loads(log.config_text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{log.path}: its config.toml is not valid TOML: {exc}") from None
    try:
        inputs = json.loads(log.meta.get("inputs", "{}"))
    except (json.JSONDecodeError, RecursionError):
        raise ConfigError(f"{log.path}: its 'inputs' metadata is not JSON") from None
    if not isinstance(inputs, dict) or not all(isinstance(e, dict) for e in inputs.values()):
        raise ConfigError(f"{log.path}: its 'inputs' metadata is not a table of input files")
    notes: list[str] = []
    overrides: list[Override] = []
    restore: list[tuple[Path, bytes]] = []
    for i, (raw_key, entry) in enumerate(inputs.items()):
        key = _input_key(log, raw_key)
        original = Path(str(entry.get("path", "")))
        sha = str(entry.get("sha256", ""))
        # a path no file can have (a NUL byte, a name too long) is a file that is gone
        if str(original) and path_problem(str(entry.get("path", ""))) is None and _same_file(original, sha):
            overrides.append(Override(key, "=", str(original)))
            continue
        name = entry.get("attachment")
        if not isinstance(name, str) or name not in log.attachments:
            raise ConfigError(
                f"{log.path}: input {key} ({str(original)[:200]}) has changed or is gone, "
                "and the log holds no copy"
            )
        target = folder / f"input-{i}{_suffix(name, str(original))}"
        restore.append((target, log.attachments[name]))
        overrides.append(Override(key, "=", str(target)))
        notes.append(f"{key}: the log's copy ({str(original)[:200]} has changed or is gone)")
    for target, content in restore:
        with open(target, "xb") as f:  # never through a link, never over a file
            f.write(content)
    return apply_overrides(data, overrides), notes
