"""The project's one way of compiling per-tick arithmetic: ``numba.njit``, configured once.

Why a compiler, and why numba
-----------------------------
On a 7-joint arm every array in the 2 ms loop has 7 elements, so a numpy call
costs its dispatch (about 0.7 us here, more inside the loop, where the caches
are cold), not its arithmetic. The controller of eq. (27) with its observer (16)
was about forty such calls, 29 us per step; the whole MuJoCo tick was about a
hundred calls, 113 us, against the 40 us that 50x real time allows
(``benchmarks/bench_sim7.py``, ``benchmarks/bench_controller.py``; the numbers
are in the README). Compiled, the same per-joint arithmetic runs in about a
microsecond plus one call's dispatch (about 0.4 us, and 0.08 us per argument):
the controller step takes 4.3 us, and the MuJoCo tick, with the simulated arm's
whole tick as one kernel (``run/lockstep.py``), 36.6 us. Numba compiles the
plain Python loops that spell the equations, so the compiled code reads like
the paper, and it needs no C compiler on the user's machine (wheels for every
platform numpy has); ``NUMBA_DISABLE_JIT=1`` runs the same functions as Python,
for a debugger.

Settings, the same for every kernel
-----------------------------------
* ``cache=True``: the machine code is written to disk and reused by later
  processes, so only the first run after an install or a change pays the
  compilation (about a second per kernel); forked workers inherit what their
  parent has loaded. The cache lives in a folder named by a hash of every source
  file of the package and of numba's version (:func:`_cache_dir`), under
  ``$NUMBA_CACHE_DIR`` or ``$XDG_CACHE_HOME/ffotsmc/numba`` (``~/.cache/...``):
  numba invalidates a cached function only when its own file changes, and the
  kernels call kernels of other modules (the compiled tick inlines the
  controller's, the observer's, the drive's ...), so a change to a callee would
  otherwise leave its callers running the old machine code.
  Importing this module does nothing of that: the folder is chosen (and the
  sources hashed) at the first compile of any kernel (:func:`_choose_cache`), and
  only then is caching switched on for the kernels. The cache is an
  optimisation, never a requirement: when that folder cannot be written (a user
  who does not own the install, a missing or read-only HOME, an unwritable
  ``XDG_CACHE_HOME`` or ``NUMBA_CACHE_DIR``, a read-only container), the kernels
  are cached in a private folder of this user's in the temporary folder
  (``ffotsmc-numba-<uid>``, mode 0700, refused if anyone else owns it), else
  compiled in memory, and one line on stderr says so, once per process.
* ``error_model="numpy"``: a division by zero gives inf or NaN, as in numpy, and
  never raises inside the loop; the loop's finiteness check then reports the
  run as diverged.
* no ``fastmath``: IEEE semantics, so NaN propagates and a diverging run is seen
  as diverged, and the results do not depend on the compiler's reassociation.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import stat
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numba
import numpy as np

F = TypeVar("F", bound=Callable[..., Any])


def _cache_dir() -> str:
    """Where the compiled kernels are cached: one folder per version of the package's
    sources and of numba (module docstring)."""
    user_cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(user_cache, "ffotsmc", "numba")
    return os.path.join(base, _sources_digest())


def _sources_digest() -> str:
    digest = hashlib.sha256(numba.__version__.encode())
    pkg = Path(__file__).resolve().parent
    for f in sorted(pkg.rglob("*.py")):
        digest.update(f.relative_to(pkg).as_posix().encode())
        digest.update(f.read_bytes())
    return digest.hexdigest()[:16]


def _writable(folder: str) -> str:
    """ "" if ``folder`` can be created and written, else why not (for the note)."""
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
    except OSError as exc:
        return f"{folder}: {exc.strerror or exc}"
    return ""


def _private_temp_folder() -> str | None:
    """This user's own cache folder in the temporary folder, or None. Machine code is
    loaded from it, so it must be ours alone: a folder someone else made (or a link)
    under that name is never used."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    folder = os.path.join(tempfile.gettempdir(), f"ffotsmc-numba-{uid}")
    try:
        os.mkdir(folder, 0o700)
    except FileExistsError:
        pass
    except OSError:
        return None
    try:
        st = os.lstat(folder)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != uid or st.st_mode & 0o077:
        return None
    sub = os.path.join(folder, _sources_digest())
    return sub if not _writable(sub) else None


#: Every kernel made by :func:`kernel`, to switch its caching on at the first compile.
_KERNELS: list[Any] = []
#: The cache folder chosen (None: in memory), once chosen; guarded by ``_LOCK``.
_chosen: list[str | None] = []
_LOCK = threading.RLock()


def _choose_cache() -> None:
    """At the first compile of any kernel: choose the cache folder and switch caching
    on for every kernel made so far (and, through :func:`kernel`, made later)."""
    with _LOCK:
        if _chosen:
            return
        folder: str | None = _cache_dir()
        why = _writable(folder)
        if why:
            folder = _private_temp_folder()
            where = f"caching in {folder}" if folder else "compiling in memory (each process compiles again)"
            print(f"note: no writable cache for compiled kernels ({why}); {where}", file=sys.stderr)
        _chosen.append(folder)
        if folder is not None:
            numba.config.CACHE_DIR = folder
            for d in _KERNELS:
                _enable_cache(d)


def _enable_cache(d: Any) -> None:
    with contextlib.suppress(RuntimeError):  # numba found no usable locator after all: in memory
        d.enable_caching()


def kernel(fn: F) -> F:
    """``fn`` compiled with the project's settings (module docstring)."""
    d = numba.njit(nogil=True, error_model="numpy")(fn)
    if not hasattr(d, "enable_caching"):  # NUMBA_DISABLE_JIT=1: the plain function
        return d  # type: ignore[no-any-return]
    with _LOCK:
        _KERNELS.append(d)
        if _chosen and _chosen[0] is not None:
            _enable_cache(d)
    compile_now = d.compile

    def compile_with_cache(sig: Any) -> Any:
        # Every compile, direct or from another kernel, goes through Dispatcher.compile.
        if not _chosen:
            _choose_cache()
        return compile_now(sig)

    d.compile = compile_with_cache
    return d  # type: ignore[no-any-return]


# --- warming up: compile or load every kernel before the loop's first tick ---------------
#
# A kernel is compiled (or loaded from the cache) on its first call: about 0.4 s for
# the first kernel of a process (numba's own start), a few ms for each one after it.
# Inside the loop that would be one very late tick: a real-time loop would miss its
# deadlines, and a simulated run's wall time would carry it. So each module that has
# kernels registers a function that calls them once on small arrays of the types the
# loop passes, and ``run.setup.prepare`` runs them all before the loop starts (a
# process that forks run workers runs them first, so that the workers inherit them).

_WARM_UPS: list[Callable[[], None]] = []
_warm: set[Callable[[], None]] = set()


def warm_up_with(fn: Callable[[], None]) -> Callable[[], None]:
    """Register ``fn`` (calls its module's kernels once) for :func:`warm_up`."""
    _WARM_UPS.append(fn)
    return fn


_compile_noted = threading.Event()


def _compile_note() -> None:
    if not _compile_noted.is_set():
        _compile_noted.set()
        sys.stderr.write(
            "note: compiling the loop's kernels (once after an install or an update; cached for later runs)\n"
        )
        sys.stderr.flush()


def _compile_listener() -> Any:
    """A numba event listener that says once, when a kernel is compiled (numba's
    ``numba:compile`` event: a real compile, never a load from the cache)."""
    from numba.core import event

    class _Note(event.Listener):
        def on_start(self, event: Any) -> None:  # noqa: ARG002
            _compile_note()

        def on_end(self, event: Any) -> None:
            pass

    return event.install_listener("numba:compile", _Note())


def warm_up() -> None:
    """Compile or load every kernel of the modules imported so far (each once per process).
    A compile (some 10 s the first time after an install) says so on stderr, once."""
    todo = [fn for fn in _WARM_UPS if fn not in _warm]
    if not todo:
        return
    with _compile_listener() if _jit_enabled() else contextlib.nullcontext():
        for fn in todo:
            fn()
            _warm.add(fn)


def _jit_enabled() -> bool:
    return os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")


@kernel
def all_finite(a: np.ndarray) -> bool:
    """Whether every value of the 1-D array ``a`` is finite (``np.isfinite(a).all()``
    in one call, for checks made every tick)."""
    for v in a:  # noqa: SIM110 - a loop is what numba compiles
        if not math.isfinite(v):
            return False
    return True


@warm_up_with
def _warm_up() -> None:
    all_finite(np.ones(1))
