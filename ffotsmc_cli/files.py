"""Opening a user's file for reading without ever waiting on it.

Configs, trajectories and logs all come from paths a user typed. A FIFO would
block ``open`` and a device such as ``/dev/zero`` would read without end, so
such paths are refused before they are read: ``os.stat`` first, then ``open``
with ``O_NONBLOCK`` (a path swapped for a FIFO since the stat does not wait),
then ``fstat`` of what was opened. One place for the config loader
(``config/types.py``) and the log reader (``logs/reader.py``); each passes its
own one-line error class.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def open_regular(
    path: Path, what: str, error: Callable[[str], Exception], open_failed: str = "cannot open"
) -> tuple[BinaryIO, int]:
    """The opened regular file (binary, read) and its size; ``error(message)`` is
    raised with one line naming ``path`` and the ``what`` file otherwise."""
    not_regular = f"{path}: not a regular file (a device, FIFO or socket), not a {what} file"
    problem = path_problem(path)
    if problem is not None:
        raise error(f"{shown_path(path)}: no {what} file can have this name: {problem}")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: {what} file not found") from None
    except OSError as exc:
        raise error(f"{path}: {open_failed}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{path}: is a directory, not a {what} file")
    if not stat.S_ISREG(st.st_mode):
        raise error(not_regular)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise error(f"{path}: {open_failed}: {exc.strerror or exc}") from None
    fh = open(fd, "rb")  # noqa: SIM115 - handed to the caller
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        fh.close()
        raise error(not_regular)
    return fh, st.st_size


#: Longest name of one path component, and of a whole path, that Linux file systems
#: take (NAME_MAX, PATH_MAX); a longer one fails every call with ENAMETOOLONG.
NAME_MAX = 255
PATH_MAX = 4096


def shown_path(path: str | os.PathLike[str], limit: int = 80) -> str:
    """A path for a one-line message: at most ``limit`` characters, no NUL byte."""
    text = os.fspath(path).replace("\0", "\\0")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def path_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot name a file on any file system (a NUL byte, a component
    longer than NAME_MAX bytes, the whole longer than PATH_MAX), or None. Checked
    before a command starts, so such a name is one line, not an error mid-run."""
    text = os.fspath(path)
    if "\0" in text:
        return "the path holds a NUL byte"
    raw = os.fsencode(text)
    if len(raw) >= PATH_MAX:
        return f"the path is {len(raw)} bytes long; at most {PATH_MAX - 1} are possible"
    longest = max(raw.split(b"/"), key=len)
    if len(longest) > NAME_MAX:
        shown = longest[:24].decode(errors="replace")
        return f"a file name of {len(longest)} bytes ({shown}...); at most {NAME_MAX} are possible"
    return None


def folder_problem(folder: str | os.PathLike[str]) -> str | None:
    """Why nothing could be written in ``folder`` (or in the folders that would be made
    for it), or None: asked before a command's work, so that an output place that
    cannot be written is one line before the work, not an error after it. Nothing is
    left behind: the nearest existing folder is tried with a file made and removed."""
    import tempfile

    problem = path_problem(folder)
    if problem is not None:
        return problem
    p = Path(os.path.abspath(folder))
    while not p.exists() and p != p.parent:
        if p.is_symlink():
            return f"{shown_path(p)} is a dangling symbolic link"
        p = p.parent
    if not p.is_dir():
        return f"{shown_path(p)} is not a folder"
    try:
        fd, probe = tempfile.mkstemp(prefix=".ffotsmc-probe-", dir=p)
    except OSError as exc:
        return f"cannot write in {shown_path(p)}: {exc.strerror or exc}"
    os.close(fd)
    os.unlink(probe)
    return None
