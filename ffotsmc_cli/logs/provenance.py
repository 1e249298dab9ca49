"""Provenance of a run: the code that ran it and the machine it ran on, for the run metadata.

The revision is read from the ``.git`` directory's files instead of running ``git``:
no subprocess at the start of a run, and no dependency on a git executable on a
robot's computer. A checkout whose ``.git`` is not a directory (a worktree, a
submodule) or no checkout at all reads as ``"unknown"``.

:func:`machine_provenance` describes what a run's numbers can depend on
(docs/reproducibility.md): the CPU as the operating system reports it (on Linux
``model name`` and ``flags`` of /proc/cpuinfo, elsewhere :mod:`platform`), the
C library and the build of its libm in use (exp, sin, pow ... are chosen by CPU
at load time; ``ffotsmc_cli/libm.py`` pins them), numpy's
SIMD dispatch (found and not found), its BLAS (the build's configuration from
``numpy.show_config`` and, read through ctypes from the loaded OpenBLAS, the
kernel and thread count in use: ``show_config`` gives only the build's, and
threadpoolctl would be a dependency for two function calls), the environment
variables that change those choices, numba's target CPU, and the versions of
python, numpy, numba, llvmlite, scipy, mujoco and pybullet. The run's arithmetic
no longer goes through BLAS, so a differing kernel should not change a number;
it is recorded so that a difference can be traced if one ever does.
:func:`provenance_differences` lists what differs between two such records
(``run --from-log`` prints it before it reruns).
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from ffotsmc_cli.libm import libm_variant


def git_revision(start: Path) -> str:
    """The checkout's HEAD commit, or "unknown" (no git call: reads .git directly)."""
    for d in (start, *start.parents):
        git = d / ".git"
        if git.is_dir():
            try:
                head = (git / "HEAD").read_text().strip()
                if head.startswith("ref: "):
                    ref = head[5:]
                    ref_file = git / ref
                    if ref_file.exists():
                        return ref_file.read_text().strip()
                    packed = git / "packed-refs"
                    if packed.exists():
                        for line in packed.read_text().splitlines():
                            if line.endswith(" " + ref):
                                return line.split()[0]
                    return "unknown"
                return head
            except OSError:
                return "unknown"
    return "unknown"


#: Environment variables that change which CPU code numpy, OpenBLAS, numba or glibc run.
CPU_ENVIRONMENT = (
    "OPENBLAS_CORETYPE",
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "NPY_DISABLE_CPU_FEATURES",
    "NPY_ENABLE_CPU_FEATURES",
    "NUMBA_CPU_NAME",
    "NUMBA_CPU_FEATURES",
    "GLIBC_TUNABLES",
)
#: The distributions whose code computes a run's numbers.
LIBRARIES = ("numpy", "numba", "llvmlite", "scipy", "mujoco", "pybullet")


def _cpuinfo() -> tuple[str, str]:
    """(model name, flags) of the first processor in /proc/cpuinfo, or ("", "")."""
    model = flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = " ".join(sorted(value.split()))
                elif not line.strip() and model:
                    break  # the first processor's block is enough
    except OSError:
        pass
    return model, flags


def _openblas_runtime() -> dict[str, Any]:
    """The kernel ("core") and thread count of the OpenBLAS numpy has loaded, via ctypes
    (its ``openblas_get_corename`` under the scipy-openblas prefixes and suffixes);
    empty where it cannot be found (another BLAS, no /proc/self/maps)."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            libs = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln})
    except OSError:
        return {}
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in ("scipy_", ""):
            for suffix in ("64_", ""):
                core = getattr(lib, f"{prefix}openblas_get_corename{suffix}", None)
                threads = getattr(lib, f"{prefix}openblas_get_num_threads{suffix}", None)
                if core is None:
                    continue
                core.restype = ctypes.c_char_p
                out: dict[str, Any] = {"core": (core() or b"").decode(errors="replace")}
                if threads is not None:
                    threads.restype = ctypes.c_int
                    out["threads"] = int(threads())
                return out
    return {}


def _numpy_config() -> dict[str, Any]:
    import numpy as np

    try:
        cfg = np.show_config(mode="dicts")
    except Exception:  # noqa: BLE001 - older numpy or a build without the dict form
        return {}
    deps = cfg.get("Build Dependencies", {})
    out: dict[str, Any] = {}
    for name in ("blas", "lapack"):
        d = deps.get(name, {})
        out[name] = {k: d[k] for k in ("name", "version", "openblas configuration") if k in d}
    simd = cfg.get("SIMD Extensions", {})
    out["simd"] = {k: list(simd.get(k, [])) for k in ("baseline", "found", "not found")}
    return out


def _versions() -> dict[str, str]:
    """The libraries' versions (a copy: read once per process, as a batch or a sweep
    prepares many runs and each reading of a distribution's metadata costs milliseconds)."""
    return dict(_installed_versions())


@functools.lru_cache(maxsize=1)
def _installed_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _numba_target() -> str:
    try:
        import llvmlite.binding as ll

        return os.environ.get("NUMBA_CPU_NAME") or ll.get_host_cpu_name()
    except Exception:  # noqa: BLE001 - numba's CPU only informs
        return "unknown"


def machine_provenance() -> dict[str, Any]:
    """What a run's numbers may depend on, on this machine (module docstring); JSON-able."""
    model, flags = _cpuinfo()
    libc = platform.libc_ver()
    return {
        "cpu_model": model or platform.processor() or platform.machine(),
        "cpu_flags": flags,
        "machine": platform.machine(),
        "os": platform.platform(),
        "libc": " ".join(v for v in libc if v) or "unknown",
        "libm": libm_variant(),
        "numba_cpu": _numba_target(),
        "numpy": _numpy_config(),
        "openblas": _openblas_runtime(),
        "environment": {k: os.environ[k] for k in CPU_ENVIRONMENT if k in os.environ},
        "versions": _versions(),
    }


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _short(v: Any, limit: int = 80) -> str:
    text = "(none)" if v is None else (" ".join(map(str, v)) if isinstance(v, list) else str(v))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def provenance_differences(logged: dict[str, Any], here: dict[str, Any] | None = None) -> list[str]:
    """One line per item of the logged provenance that differs on this machine
    (``here``, default :func:`machine_provenance`), as "key: logged X, here Y"; the CPU
    flags as the flags only one side has."""
    here = machine_provenance() if here is None else here
    a, b = _flatten(logged), _flatten(here)
    lines = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if va == vb:
            continue
        if key == "cpu_flags" and isinstance(va, str) and isinstance(vb, str):
            fa, fb = set(va.split()), set(vb.split())
            parts = []
            if fa - fb:
                parts.append("only in the log: " + _short(sorted(fa - fb), 200))
            if fb - fa:
                parts.append("only here: " + _short(sorted(fb - fa), 200))
            lines.append(f"{key}: " + "; ".join(parts))
            continue
        lines.append(f"{key}: logged {_short(va)}, here {_short(vb)}")
    return lines
