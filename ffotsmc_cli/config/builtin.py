"""Where the built-in configs and trajectories live, installed or in a checkout.

A wheel carries them under ``ffotsmc_cli/data/`` (see pyproject.toml); an
editable install or a plain checkout finds them at the repository root.
"""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parents[1]  # the ffotsmc_cli package

#: Name of the experiment ``ffotsmc run`` starts without arguments.
DEFAULT_CONFIG = "sim-iiwa/assembly"


def data_root() -> Path:
    """The folder holding ``configs/`` and ``trajectories/``."""
    packaged = _PKG / "data"
    if (packaged / "configs").is_dir():
        return packaged
    return _PKG.parent


def configs_dir() -> Path:
    return data_root() / "configs"


#: The folder of ``configs/`` holding sweep files, not experiments.
SWEEPS = "sweeps"


def _builtin(sweeps: bool) -> dict[str, Path]:
    root = configs_dir()
    if not root.is_dir():
        return {}
    found = {p.relative_to(root).with_suffix("").as_posix(): p for p in sorted(root.rglob("*.toml"))}
    return {k: v for k, v in found.items() if k.startswith(SWEEPS + "/") == sweeps}


def builtin_configs() -> dict[str, Path]:
    """Built-in experiment names (``siso/paper-fig3``) -> file paths."""
    return _builtin(sweeps=False)


def builtin_sweeps() -> dict[str, Path]:
    """Built-in sweep names (``sweeps/siso-montecarlo``) -> file paths."""
    return _builtin(sweeps=True)


def resolve_config(name_or_path: str | None) -> Path:
    """A path if it exists, else a built-in config's name (with or without .toml)."""
    if name_or_path is None:
        name_or_path = DEFAULT_CONFIG
    from ffotsmc_cli.files import path_problem

    p = Path(name_or_path)
    if path_problem(p) is not None:
        return p  # the loader says why no file can have this name
    if p.exists():
        return p
    configs = builtin_configs() | builtin_sweeps()
    key = name_or_path.removesuffix(".toml")
    if key in configs:
        return configs[key]
    # A bare file stem is accepted when it names exactly one built-in config.
    matches = [v for k, v in configs.items() if k.rsplit("/", 1)[-1] == key]
    if len(matches) == 1:
        return matches[0]
    return p  # let the loader report "not found" on the path as given
