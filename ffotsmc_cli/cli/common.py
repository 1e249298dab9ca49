"""What every command shares: exit codes, the one-line failure, loading a config."""

from __future__ import annotations

import warnings
from pathlib import Path

import typer

# numpy's floating-point RuntimeWarnings (overflow, invalid value, divide by zero) on
# a diverged or crafted log's inf and NaN: the commands show such values as "failed"
# or "-", and a warning with a source line on stderr would break the one-line promise.
for _msg in (r"(overflow|invalid value|divide by zero|underflow) encountered", r"Mean of empty slice"):
    warnings.filterwarnings("ignore", message=_msg, category=RuntimeWarning)

#: A run that started but failed (diverged, safety stop, cannot write its log).
EXIT_RUN_FAILED = 1
#: Bad input: a wrong config, a missing or corrupt file, a bad option.
EXIT_BAD_INPUT = 2
#: Stopped by SIGINT (128 + 2), as a shell reports it.
EXIT_INTERRUPTED = 130


def fail(message: str, code: int = EXIT_BAD_INPUT) -> typer.Exit:
    """Print ``error: message`` on stderr; the caller raises what this returns."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def load(config: str | None, sets: list[str] | None = None):  # noqa: ANN201 - (Path, Experiment, str)
    """Resolve a path or built-in name and load it with the ``--set`` overrides;
    a bad config or override exits 2 with one line."""
    from ffotsmc_cli.config import ConfigError, load_experiment
    from ffotsmc_cli.config.builtin import resolve_config
    from ffotsmc_cli.config.overrides import parse_overrides

    path = resolve_config(config)
    try:
        exp, text = load_experiment(path, parse_overrides(sets or []))
    except ConfigError as exc:
        raise fail(str(exc)) from None
    return path, exp, text


#: The ``--set`` option, shared by run, compare, validate (and sweep's base).
SET_HELP = (
    "Override a config key: KEY=VALUE in TOML syntax (controller.lambda1=5, "
    "'controller.eta=[10,10]'), KEY*=FACTOR to scale; repeatable."
)


def with_path(path: Path, exc: Exception) -> str:
    """A config error found after loading (e.g. while building the controller)
    names the file too, as the loader's messages do."""
    text = str(exc)
    return text if text.startswith(str(path)) else f"{path}: {text}"
