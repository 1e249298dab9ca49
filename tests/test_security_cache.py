"""The compiled-kernel cache is an optimisation: with no writable cache folder the tool
still works, and says so in one line (ffotsmc_cli/jit.py).

Importing the package chooses nothing and writes nothing; the folder is chosen at the
first compile. Each case runs the real command in a new process.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

RUN = ["run", "siso/paper-fig3", "--set", "run.duration_s=0.1", "-q"]
NOTE = "note: no writable cache for compiled kernels"


def _ffotsmc(args: list[str], env: dict[str, str], **popen) -> subprocess.CompletedProcess:  # noqa: ANN003
    return subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args],
        env={k: v for k, v in env.items() if v is not None},
        capture_output=True,
        text=True,
        timeout=600,
        **popen,
    )


def _env(tmp: Path, **changes: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update({"PYTHONUNBUFFERED": "1", "TMPDIR": str(tmp)})
    env.update({k: v for k, v in changes.items() if v is not None})
    return env


#: The line while kernels compile (a cold cache), which these runs may print besides.
COMPILING = "note: compiling the loop's kernels"


def _notes(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith(NOTE)]


def _other_lines(stderr: str) -> list[str]:
    """stderr's lines that are neither the cache note nor the compile note."""
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith((NOTE, COMPILING))]


def test_importing_the_package_sets_no_cache_folder() -> None:
    code = (
        "import numba, ffotsmc_cli.jit, ffotsmc_cli.control.controller, ffotsmc_cli.run;"
        "print(repr(numba.config.CACHE_DIR))"
    )
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "''", r.stdout


@pytest.fixture(scope="module")
def shared_tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One temporary folder for the cases below: the first compiles, the others load."""
    return tmp_path_factory.mktemp("tmpdir")


# /proc refuses a new folder even to root: an unwritable place whoever runs the test.
UNWRITABLE = "/proc/ffotsmc-no-cache"


@pytest.mark.parametrize(
    "changes",
    [
        {"NUMBA_CACHE_DIR": UNWRITABLE},
        {"XDG_CACHE_HOME": UNWRITABLE},
        {"HOME": UNWRITABLE, "XDG_CACHE_HOME": None},
    ],
    ids=["NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "HOME"],
)
def test_an_unwritable_cache_folder_costs_only_one_line(
    shared_tmp: Path, tmp_path: Path, changes: dict
) -> None:
    env = _env(shared_tmp, **changes)
    log = tmp_path / "a.mcap"
    r = _ffotsmc([*RUN, "--log", str(log)], env)
    assert r.returncode == 0, r.stderr
    notes = _notes(r.stderr)
    assert len(notes) == 1 and UNWRITABLE in notes[0], r.stderr
    assert f"caching in {shared_tmp}" in notes[0]
    assert log.exists()
    # the private folder is reused by the next process (no compile again), and it is ours alone
    private = shared_tmp / f"ffotsmc-numba-{os.getuid()}"
    assert private.is_dir() and (private.stat().st_mode & 0o077) == 0
    r = _ffotsmc(["validate", "siso/paper-fig3"], env)
    assert r.returncode == 0 and len(_notes(r.stderr)) <= 1, r.stderr


def test_a_temporary_folder_someone_else_could_write_is_not_used(tmp_path: Path) -> None:
    """A world-writable ``ffotsmc-numba-<uid>`` (someone could plant machine code in it)
    is refused: the kernels are compiled in memory, and the run still works."""
    planted = tmp_path / f"ffotsmc-numba-{os.getuid()}"
    planted.mkdir()
    planted.chmod(0o777)
    r = _ffotsmc([*RUN, "--log", str(tmp_path / "a.mcap")], _env(tmp_path, NUMBA_CACHE_DIR=UNWRITABLE))
    assert r.returncode == 0, r.stderr
    notes = _notes(r.stderr)
    assert len(notes) == 1 and "compiling in memory" in notes[0], r.stderr
    assert list(planted.iterdir()) == []


def _nobody() -> tuple[int, int] | None:
    try:
        import pwd

        pw = pwd.getpwnam("nobody")
    except (ImportError, KeyError):
        return None
    return pw.pw_uid, pw.pw_gid


def _as(uid: int, gid: int):  # noqa: ANN202
    def demote() -> None:
        os.setgroups([])
        os.setgid(gid)
        os.setuid(uid)

    return demote


def test_an_unprivileged_user_without_a_home_can_run(tmp_path: Path) -> None:
    """User ``nobody`` (who owns neither the install nor any cache folder; HOME is a
    folder that does not exist)."""
    ids = _nobody()
    if os.geteuid() != 0 or ids is None:
        pytest.skip("needs to start a process as another user (run as root, with a 'nobody' user)")
    uid, gid = ids
    try:
        probe = subprocess.run(
            [sys.executable, "-c", "import ffotsmc_cli"], preexec_fn=_as(uid, gid), capture_output=True
        )
    except OSError:
        probe = None
    if probe is None or probe.returncode != 0:
        pytest.skip(f"user nobody cannot run this interpreter or read the package ({sys.executable})")
    work = Path(tempfile.mkdtemp(prefix="ffotsmc-nobody-"))
    os.chmod(work, 0o777)
    env = _env(work, HOME="/nonexistent", XDG_CACHE_HOME=None)
    r = _ffotsmc([*RUN, "--log", str(work / "a.mcap")], env, preexec_fn=_as(uid, gid), cwd=work)
    assert r.returncode == 0, r.stderr
    assert len(_notes(r.stderr)) == 1, r.stderr


def test_without_a_home_a_plot_costs_no_further_line(shared_tmp: Path, tmp_path: Path) -> None:
    """matplotlib also wants a folder under HOME; its complaints are not the user's business."""
    env = _env(shared_tmp, HOME=UNWRITABLE, XDG_CACHE_HOME=None, MPLCONFIGDIR=None)
    env.pop("MPLCONFIGDIR", None)
    png = tmp_path / "cmp.png"
    args = ["compare", "siso/paper-fig3", "--set", "run.duration_s=0.2", "--variants", "SMCSPO,TSMCSPO"]
    r = _ffotsmc([*args, "--log-dir", str(tmp_path / "logs"), "--plot", str(png), "-q"], env)
    assert r.returncode == 0, r.stderr
    assert _other_lines(r.stderr) == [] and len(_notes(r.stderr)) == 1, r.stderr
    assert png.read_bytes()[:4] == b"\x89PNG"
