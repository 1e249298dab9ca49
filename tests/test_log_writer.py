"""The writer's file handling: exclusive create, and a full disk is one OSError line."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ffotsmc_cli.logs import JOINT_SIGNALS, LogWriter, read_log
from ffotsmc_cli.logs import writer as writer_module


def _writer(path: Path, **kw) -> LogWriter:  # noqa: ANN003
    return LogWriter(
        path, n_joints=2, with_ee=False, metadata={"name": "w"}, config_text="", start_time_ns=0, **kw
    )


def _ticks(w: LogWriter, n: int) -> None:
    z = np.zeros(2)
    for k in range(n):
        w.write(k, k * 0.002, [z] * len(JOINT_SIGNALS), None, None, 0.002, 0.0, 0.0, False)


def test_an_existing_file_is_not_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError) as exc:
        _writer(path)
    assert isinstance(exc.value, OSError) and "\n" not in str(exc.value)
    assert path.read_bytes() == b"precious"  # nothing written


def test_overwrite_replaces_the_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(b"old" * 100_000)
    w = _writer(path, overwrite=True)
    _ticks(w, 10)
    w.finish("completed")
    log = read_log(path)
    assert log.samples == 10 and not log.truncated and not log.damaged


def test_a_short_write_is_an_oserror_not_an_assertion(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """os.write returning fewer bytes (a full disk): OSError, one line, and again on finish."""
    path = tmp_path / "short.mcap"
    w = _writer(path, chunk_size=4096)
    real = os.write
    monkeypatch.setattr(writer_module.os, "write", lambda fd, data: real(fd, bytes(data)[: len(data) // 2]))
    with pytest.raises(OSError) as exc:
        _ticks(w, 100)
    assert exc.value.errno == errno.ENOSPC and "short write" in str(exc.value)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)
    with pytest.raises(OSError):
        w.finish("crashed", "disk full")
    monkeypatch.undo()
    log = read_log(path)  # what reached the file is a truncated log, not garbage
    assert log.truncated and log.end is None


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EFBIG])
def test_a_failing_write_is_an_oserror(tmp_path: Path, monkeypatch, code: int) -> None:  # noqa: ANN001
    path = tmp_path / "fail.mcap"
    w = _writer(path, chunk_size=4096)

    def failing(fd: int, data: bytes) -> int:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(writer_module.os, "write", failing)
    with pytest.raises(OSError) as exc:
        _ticks(w, 100)
    assert exc.value.errno == code and "\n" not in str(exc.value)
    with pytest.raises(OSError):
        w.finish("crashed")
    w.finish("crashed")  # idempotent: closed by the first call, whatever happened in it
    monkeypatch.undo()


def test_the_file_size_limit_is_an_oserror_in_a_real_process(tmp_path: Path) -> None:
    """RLIMIT_FSIZE (SIGXFSZ ignored): the kernel's short write and EFBIG, as on a full disk."""
    path = tmp_path / "limited.mcap"
    code = textwrap.dedent(
        f"""
        import resource, signal, sys
        import numpy as np
        from ffotsmc_cli.logs import JOINT_SIGNALS, LogWriter
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))
        w = LogWriter({str(path)!r}, n_joints=2, with_ee=False, metadata={{}}, config_text="",
                      start_time_ns=0, chunk_size=8192)
        z = np.zeros(2)
        try:
            for k in range(100_000):
                w.write(k, k * 0.002, [z] * len(JOINT_SIGNALS), None, None, 0.002, 0.0, 0.0, False)
        except OSError as exc:
            print(type(exc).__name__, exc.errno, exc, sep="|")
        try:
            w.finish("crashed", "disk full")
        except OSError as exc:
            print("finish", type(exc).__name__, sep="|")
        """
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2, out.stdout
    name, err, msg = lines[0].split("|")
    assert name == "OSError" and int(err) in (errno.EFBIG, errno.ENOSPC) and str(path) in msg
    assert lines[1] == "finish|OSError"
    log = read_log(path)
    assert log.truncated and log.samples > 0 and path.stat().st_size <= 60_000
    assert np.array_equal(log.data["k"], np.arange(log.samples))


def _note(w: LogWriter) -> None:
    """A message of a topic of its own, at the last tick's time."""
    cid = w.add_channel("/note", "note", "", schema_encoding="jsonschema", message_encoding="json")
    w.write_raw(cid, w.last_time_ns, b"{}")


@pytest.mark.parametrize("chunk_size", [4096, 256 * 1024])
def test_blocks_of_rows_are_the_file_of_rows_one_by_one(tmp_path: Path, chunk_size: int) -> None:
    """``write_rows`` (a lock-step batch's path) writes the same bytes as ``write_row`` per
    tick: records, chunk boundaries, message indexes, summary; with an end effector,
    slices of every length from one tick to more than a chunk, and a message of
    another topic between them."""
    rng = np.random.default_rng(3)
    h, ticks = 0.002, 1500
    paths = [tmp_path / "one.mcap", tmp_path / "blocks.mcap"]
    writers = [
        LogWriter(p, n_joints=3, with_ee=True, metadata={"name": "w"}, config_text="x = 1\n",
                  start_time_ns=1_700_000_000_123_456_789, chunk_size=chunk_size)
        for p in paths
    ]  # fmt: skip
    rows = rng.standard_normal((ticks, writers[0].row_size))
    compute = rng.uniform(1e-6, 1e-4, ticks)
    for k in range(ticks):
        writers[0].write_row(k, k * h, rows[k], h, float(compute[k]), 0.0, False)
        if k == 700:
            _note(writers[0])
    k = 0
    for size in [1, 2, 47, 48, 49, 3, 300, 250, 1, 900]:
        stop = min(ticks, k + size)
        if k <= 700 < stop:  # the other topic's message after tick 700, as above
            writers[1].write_rows(k, rows[k:701], h, compute[k:701])
            _note(writers[1])
            k = 701
        writers[1].write_rows(k, rows[k:stop], h, compute[k:stop])
        k = stop
    assert k == ticks
    for w in writers:
        w.finish("completed")
    assert paths[0].read_bytes() == paths[1].read_bytes()
    log = read_log(paths[1])
    assert log.samples == ticks and not log.damaged
    np.testing.assert_array_equal(log.data["compute_s"], compute)


def test_rows_of_the_wrong_shape_are_refused(tmp_path: Path) -> None:
    w = _writer(tmp_path / "w.mcap")
    with pytest.raises(ValueError, match="tick rows"):
        w.write_rows(0, np.zeros((4, w.row_size + 1)), 0.002, np.zeros(4))
    with pytest.raises(ValueError, match="tick rows"):
        w.write_rows(0, np.zeros((4, w.row_size)), 0.002, np.zeros(3))
    w.finish("completed")
