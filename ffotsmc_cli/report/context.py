"""Where a result came from: the commit, the machine, the library versions, a config's hash.

The commit is asked of ``git`` (``rev-parse HEAD`` and whether the work tree has
changes) in the folder of the installed package, which also works in a git
worktree; without git it falls back to reading ``.git`` (``logs/provenance.py``).
The machine is :func:`~ffotsmc_cli.logs.provenance.machine_provenance`'s record
(CPU model, libm build, versions of the libraries that compute a run) with the
number of cores this process may use, and the versions of the libraries that
schedule and store the runs (Optuna, Dask, mcap, matplotlib) beside them.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from ffotsmc_cli import __version__
from ffotsmc_cli.logs.provenance import git_revision, machine_provenance

#: Libraries a report names beside those of a run's arithmetic (LIBRARIES in logs/provenance.py).
SCHEDULING_LIBRARIES = ("optuna", "dask", "distributed", "mcap", "matplotlib", "pydantic", "typer")
_PACKAGE_DIR = Path(__file__).resolve().parent.parent


def commit() -> str:
    """HEAD of the checkout the package runs from, ``+ local changes`` when the work tree
    differs from it, or ``unknown`` (an installed wheel, no git)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=_PACKAGE_DIR, capture_output=True, text=True, timeout=10
        )
        if head.returncode == 0 and head.stdout.strip():
            status = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=_PACKAGE_DIR,
                capture_output=True,
                text=True,
                timeout=10,
            )
            dirty = status.returncode == 0 and status.stdout.strip() != ""
            return head.stdout.strip() + (" + local changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return git_revision(_PACKAGE_DIR)


def cores() -> int:
    """Cores this process may run on (its affinity mask), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def sha256_file(path: str | Path) -> str:
    """The first 16 hex digits of the file's SHA-256, or ``unreadable``."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
    except OSError:
        return "unreadable"


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass
class Machine:
    """The machine and code of a report, or of one section (from a log's record)."""

    cpu: str
    cores: int | None
    libm: str
    versions: dict[str, str] = field(default_factory=dict)
    commit: str = "unknown"

    def line(self) -> str:
        """One line: CPU, cores, libm and the versions, as a report's sections state them."""
        n = f", {self.cores} cores" if self.cores else ""
        vers = ", ".join(f"{k} {v}" for k, v in self.versions.items())
        return f"{self.cpu}{n}; libm {self.libm}; {vers}"

    def to_json(self) -> dict[str, Any]:
        return {
            "cpu": self.cpu,
            "cores": self.cores,
            "libm": self.libm,
            "versions": self.versions,
            "commit": self.commit,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Machine:
        return cls(
            cpu=str(d.get("cpu", "?")),
            cores=d.get("cores"),
            libm=str(d.get("libm", "?")),
            versions={str(k): str(v) for k, v in dict(d.get("versions", {})).items()},
            commit=str(d.get("commit", "unknown")),
        )


def this_machine() -> Machine:
    """This machine and checkout, now."""
    prov = machine_provenance()
    versions = {"ffotsmc": __version__, **prov.get("versions", {})}
    for name in SCHEDULING_LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return Machine(
        cpu=str(prov.get("cpu_model", "?")),
        cores=cores(),
        libm=str(prov.get("libm", "?")),
        versions=versions,
        commit=commit(),
    )


def machine_of_log(meta: dict[str, str]) -> Machine:
    """The machine a log records (``provenance`` in its metadata; no core count there)."""
    import json

    try:
        prov = json.loads(meta.get("provenance", "{}"))
    except ValueError:
        prov = {}
    if not isinstance(prov, dict):
        prov = {}
    versions = {"ffotsmc": meta.get("version", "?"), **dict(prov.get("versions", {}))}
    return Machine(
        cpu=str(prov.get("cpu_model", "not recorded")),
        cores=None,
        libm=str(prov.get("libm", "not recorded")),
        versions={str(k): str(v) for k, v in versions.items()},
        commit=meta.get("git_revision", "unknown"),
    )
