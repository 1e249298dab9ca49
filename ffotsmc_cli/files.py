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
