"""What every command shares: exit codes, the one-line failure, loading a config."""

from __future__ import annotations

import errno
import functools
import inspect
import logging
import os
import stat
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from typer.core import TyperGroup
from typer.models import ArgumentInfo

from ffotsmc_cli.files import path_problem, shown_path

try:  # typer vendors click since 0.2x; the exceptions are those of its own copy
    from typer._click import exceptions as click_exceptions
except ImportError:  # pragma: no cover - an older typer on the real click
    from click import exceptions as click_exceptions

# numpy's floating-point RuntimeWarnings (overflow, invalid value, divide by zero) on
# a diverged or crafted log's inf and NaN: the commands show such values as "failed"
# or "-", and a warning with a source line on stderr would break the one-line promise.
for _msg in (r"(overflow|invalid value|divide by zero|underflow) encountered", r"Mean of empty slice"):
    warnings.filterwarnings("ignore", message=_msg, category=RuntimeWarning)
# Without a writable HOME, matplotlib logs two warnings (a failed mkdir, a temporary
# cache folder it made instead) on every plot; the plot is drawn all the same.
logging.getLogger("matplotlib").setLevel(logging.ERROR)
# python-can logs its own lines beside the exception it raises (an interface that
# cannot open, "VirtualBus was not properly shut down" from a bus's finaliser after a
# failed run); the command's one line already says what went wrong.
logging.getLogger("can").setLevel(logging.CRITICAL)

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


def check_out(path: Path, option: str, force: bool) -> None:
    """An output file a command is about to write: refused (one line, exit 2) if it
    exists and ``force`` is not given, and always if it is not a regular file (a FIFO
    would block the write, a device would swallow it) or a folder. Checked before the
    work that produces it, so nothing runs for an output that cannot be written."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise fail(f"{option}: {path}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise fail(f"{option}: {path} is a folder")
    if not stat.S_ISREG(st.st_mode):
        raise fail(f"{option}: {path} is not a regular file (a device, FIFO or socket)")
    if not force:
        raise fail(f"{option}: {path} exists; give --force to replace it")


def write_out(path: Path, text: str, option: str, force: bool) -> None:
    """Write ``text`` to ``path`` as :func:`check_out` allows: created exclusively, or
    (``force``) replaced only if it is a regular file; never opened to wait on a FIFO."""
    check_out(path, option, force)
    flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    flags |= os.O_TRUNC if force else os.O_EXCL
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, flags, 0o666)
    except FileExistsError:
        raise fail(f"{option}: {path} exists; give --force to replace it") from None
    with open(fd, "w", encoding="utf-8") as fh:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise fail(f"{option}: {path} is not a regular file (a device, FIFO or socket)")
        fh.write(text)


class OneLineGroup(TyperGroup):
    """The app's group: a usage error (an unknown option, a missing argument, a value
    out of its range) is one line, ``error: ...; see 'ffotsmc CMD -h'``, exit 2,
    instead of click's Usage, Try and Error lines."""

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:  # noqa: D102
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click_exceptions.NoArgsIsHelpError as exc:  # no arguments: the help itself
            exc.show()
            sys.exit(exc.exit_code)
        except click_exceptions.UsageError as exc:
            message = " ".join(exc.format_message().split()).rstrip(".")
            hint = f"; see '{exc.ctx.command_path} -h'" if exc.ctx is not None else ""
            typer.echo(f"error: {message}{hint}", err=True)
            sys.exit(EXIT_BAD_INPUT)
        except click_exceptions.ClickException as exc:
            typer.echo(f"error: {' '.join(exc.format_message().split())}", err=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            typer.echo("interrupted", err=True)
            sys.exit(EXIT_INTERRUPTED)
        sys.exit(rv if isinstance(rv, int) else 0)


def _option_name(name: str, info: Any) -> str:
    if isinstance(info, ArgumentInfo):
        return name.upper()
    decls = [d for d in (getattr(info, "param_decls", None) or ()) if d.startswith("--")]
    return decls[0] if decls else "--" + name.replace("_", "-")


def checked_paths(callback: Callable[..., Any]) -> Callable[..., Any]:
    """``callback`` (a command) that first checks every path it was given: a name no
    file system can hold (a NUL byte, a component over 255 bytes) is one line and
    exit 2 before any work starts. A name too long found later (a file a config
    names, joined to its folder) is one line and exit 2 too, not an internal error."""
    sig = inspect.signature(callback)

    @functools.wraps(callback)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        for name, value in sig.bind_partial(*args, **kwargs).arguments.items():
            for v in value if isinstance(value, (list, tuple)) else (value,):
                problem = path_problem(v) if isinstance(v, Path) else None
                if problem is not None:
                    option = _option_name(name, sig.parameters[name].default)
                    raise fail(f"{option}: {shown_path(v)}: {problem}")
        try:
            return callback(*args, **kwargs)
        except OSError as exc:
            if exc.errno != errno.ENAMETOOLONG:
                raise
            raise fail(f"{shown_path(exc.filename or '')}: file name too long for the file system") from None

    return wrapper


def check_scheduler(scheduler: str | None) -> None:
    """An empty ``--scheduler`` is a mistake (an unset shell variable), not a request to
    run locally: one line and exit 2."""
    if scheduler is not None and not scheduler.strip():
        raise fail("--scheduler: empty; give the Dask scheduler's address (tcp://HOST:8786), or leave it out")
