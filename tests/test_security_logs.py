"""A log is untrusted input: what a crafted or damaged one can and cannot make the tool do.

* ``run --from-log`` restores the attached input files only into a folder of its
  own, under names it chooses, after every entry was checked, and leaves nothing
  behind (run/inputs.py);
* one flipped byte in the run record or in the tick channel's records costs no
  tick (logs/integrity.py, logs/reader.py);
* every attachment the writer makes reads back (the limits agree).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import PAPER_FIG3, cli

from ffotsmc_cli.logs import JOINT_SIGNALS, TICK_TOPIC, LogWriter, read_log
from ffotsmc_cli.logs.integrity import MAX_ATTACHMENT, META_RUN_COPY

H = 0.002
CSV = "t,x1\n0.0,0.0\n0.1,0.001\n0.2,0.0\n"


def _csv_config(folder: Path) -> str:
    """paper-fig3 (0.2 s) following a CSV trajectory file ``traj.csv`` beside it."""
    text = PAPER_FIG3.read_text()
    text = text.replace('type = "constant"\nposition = 0.0', 'type = "csv"\nfile = "traj.csv"')
    text = text.replace("duration_s = 5.0", "duration_s = 0.2")
    (folder / "traj.csv").write_text(CSV)
    return text


def _crafted_log(
    path: Path, config_text: str, inputs: dict, attachments: list[tuple[str, str, bytes]]
) -> None:
    """A sound log (written by the tool's writer) whose metadata and attachments are the given ones."""
    w = LogWriter(
        path,
        n_joints=1,
        with_ee=False,
        metadata={
            "name": "crafted",
            "variant": "FFOTSMCSPO",
            "sample_time_s": repr(H),
            "inputs": json.dumps(inputs),
        },
        config_text=config_text,
        start_time_ns=0,
        attachments=attachments,
    )
    for k in range(10):
        w.write(k, k * H, tuple(np.zeros((len(JOINT_SIGNALS), 1))), None, None, 0.0, 0.0, 0.0, False)
    w.finish("completed")


def _cli_tmp(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    """``ffotsmc ARGS`` with its temporary folders in ``tmp``, so the test sees all it leaves."""
    tmp.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="120", TMPDIR=str(tmp))
    return subprocess.run(
        [sys.executable, "-m", "ffotsmc_cli.cli", *args], env=env, capture_output=True, text=True, timeout=300
    )


ESCAPES = {
    "key climbs out": "../../../../escaped",
    "key is absolute": "/tmp/escaped/trajectory.file",
    "key is not a file field": "trajectory.type",
    "key is empty": "",
}


@pytest.mark.parametrize("case", list(ESCAPES))
def test_a_crafted_log_writes_nowhere_and_leaves_nothing(tmp_path: Path, case: str) -> None:
    key = ESCAPES[case]
    victim = tmp_path / "victim"
    victim.mkdir()
    log = tmp_path / "crafted.mcap"
    name = "input/" + key + "/../../../../victim/pwned.csv"
    _crafted_log(
        log,
        _csv_config(tmp_path),
        {key: {"path": str(tmp_path / "gone.csv"), "sha256": "0" * 64, "attachment": name}},
        [(name, "text/csv", b"t,x\n0,0\n")],
    )
    tmp = tmp_path / "tmp"
    r = _cli_tmp(tmp, "run", "--from-log", str(log), "--log", str(tmp_path / "out.mcap"), "-q")
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr
    assert list(victim.iterdir()) == []
    assert not any(p.name == "pwned.csv" for p in tmp_path.rglob("*"))
    assert list(tmp.iterdir()) == []  # no restored folder left behind
    assert not (tmp_path / "out.mcap").exists()


def test_a_restored_input_gets_a_name_of_the_tools_choosing(tmp_path: Path) -> None:
    """A sound key, but the attachment's name points elsewhere: the copy is written in
    the tool's own folder anyway, the run works, and the folder is gone afterwards."""
    log = tmp_path / "crafted.mcap"
    name = "input/trajectory.file/../../../../../victim.csv"
    _crafted_log(
        log,
        _csv_config(tmp_path),
        {"trajectory.file": {"path": str(tmp_path / "gone.csv"), "sha256": "0" * 64, "attachment": name}},
        [(name, "text/csv", CSV.encode())],
    )
    tmp = tmp_path / "tmp"
    out = tmp_path / "out.mcap"
    r = _cli_tmp(tmp, "run", "--from-log", str(log), "--log", str(out), "-q")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "trajectory.file: the log's copy" in r.stderr
    restored = json.loads(read_log(out).meta["inputs"])["trajectory.file"]["path"]
    assert Path(restored).name == "input-0.csv"
    assert Path(restored).parent.parent == tmp
    assert list(tmp.iterdir()) == []
    assert not any(p.name == "victim.csv" for p in Path("/").glob("*"))


def test_a_path_in_the_log_that_is_a_fifo_is_never_opened(tmp_path: Path) -> None:
    """The log's original path is only compared by content, never waited on."""
    fifo = tmp_path / "traj.fifo"
    os.mkfifo(fifo)
    log = tmp_path / "crafted.mcap"
    name = "input/trajectory.file/traj.csv"
    _crafted_log(
        log,
        _csv_config(tmp_path),
        {"trajectory.file": {"path": str(fifo), "sha256": "0" * 64, "attachment": name}},
        [(name, "text/csv", CSV.encode())],
    )
    r = cli("run", "--from-log", str(log), "--log", str(tmp_path / "o.mcap"), "-q", timeout=120)
    assert r.returncode == 0, r.stderr


def test_an_attachment_as_large_as_the_writer_makes_reads_back(tmp_path: Path) -> None:
    """The writer attaches up to MAX_ATTACHMENT bytes; the reader reads that much back
    (a 20 MiB trajectory used to make a log that read as damaged)."""
    assert MAX_ATTACHMENT >= 20 * 1024 * 1024
    big = np.random.default_rng(0).bytes(20 * 1024 * 1024)
    path = tmp_path / "big.mcap"
    _crafted_log(path, "[run]\n", {}, [("input/trajectory.file/big.csv", "text/csv", big)])
    log = read_log(path)
    assert not log.damaged, log.damage
    assert log.attachments["input/trajectory.file/big.csv"] == big
    assert log.samples == 10


# --- one flipped byte ---------------------------------------------------------------------------


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, total length) of the top-level records up to the first chunk."""
    out = []
    off = 8
    while data[off] != 0x06:
        length = struct.unpack_from("<Q", data, off + 1)[0]
        out.append((off, data[off], 9 + length))
        off += 9 + length
    return out


@pytest.fixture(scope="module")
def sound_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from test_log import write_log

    path = tmp_path_factory.mktemp("flip") / "sound.mcap"
    write_log(path, n=2, samples=300, chunk_size=4096)
    return path


def _flip_each(data: bytes, start: int, length: int):  # noqa: ANN202 - a generator of variants
    for i in range(start, start + length):
        for bit in (0x01, 0x40):
            flipped = bytearray(data)
            flipped[i] ^= bit
            yield i, bytes(flipped)


def _read_all_ticks(path: Path, data: bytes, where: str) -> None:
    path.write_bytes(data)
    log = read_log(path)
    assert log.samples == 300, (where, log.damage, log.truncation)
    assert log.data["k"].tolist() == list(range(300)), where


def test_one_flipped_byte_in_the_run_record_costs_no_tick(sound_log: Path, tmp_path: Path) -> None:
    data = sound_log.read_bytes()
    runs = [(o, n) for o, op, n in _records(data) if op == 0x0C]
    assert len(runs) == 2  # the run record and its copy
    off, length = runs[0]
    target = tmp_path / "flipped.mcap"
    for i, flipped in _flip_each(data, off, length):
        _read_all_ticks(target, flipped, f"run record, byte {i - off}")
    log = read_log(sound_log)
    assert not log.damaged and "crc32" not in log.meta  # the seal is checked, not shown


def test_one_flipped_byte_in_the_tick_channel_or_schema_costs_no_tick(
    sound_log: Path, tmp_path: Path
) -> None:
    data = sound_log.read_bytes()
    recs = _records(data)
    channel = next((o, n) for o, op, n in recs if op == 0x04)  # the first channel: the ticks'
    schema = next((o, n) for o, op, n in recs if op == 0x03)
    assert TICK_TOPIC.encode() in data[channel[0] : channel[0] + channel[1]]
    target = tmp_path / "flipped.mcap"
    for label, (off, length) in (("tick channel", channel), ("tick schema", schema)):
        for i, flipped in _flip_each(data, off, length):
            _read_all_ticks(target, flipped, f"{label}, byte {i - off}")


def test_the_copy_of_the_run_record_is_the_same_record(sound_log: Path) -> None:
    from mcap.reader import make_reader

    with open(sound_log, "rb") as fh:
        records = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert records[META_RUN_COPY] == records["ffotsmc"] and "crc32" in records["ffotsmc"]


def test_one_flipped_byte_in_the_end_record_costs_no_tick(sound_log: Path, tmp_path: Path) -> None:
    data = sound_log.read_bytes()
    off = 8
    end = None
    while data[off] != 0x0F:  # the last metadata record before the end of the data section
        length = struct.unpack_from("<Q", data, off + 1)[0]
        if data[off] == 0x0C:
            end = (off, 9 + length)
        off += 9 + length
    assert end is not None
    target = tmp_path / "flipped.mcap"
    for i, flipped in _flip_each(data, *end):
        _read_all_ticks(target, flipped, f"end record, byte {i - end[0]}")


def test_one_flipped_byte_anywhere_costs_at_most_its_chunk(sound_log: Path, tmp_path: Path) -> None:
    """A sample of offsets over the whole file (every 89th byte, two bits each)."""
    good = read_log(sound_log)
    per_chunk = -(-good.samples // good.chunks)
    data = sound_log.read_bytes()
    target = tmp_path / "flipped.mcap"
    for i in range(8, len(data) - 8, 89):
        for bit in (0x01, 0x40):
            flipped = bytearray(data)
            flipped[i] ^= bit
            target.write_bytes(bytes(flipped))
            log = read_log(target)
            lost = good.samples - log.samples
            assert lost <= 2 * per_chunk, (i, bit, lost, log.damage)
            assert lost == 0 or log.damaged or log.truncated, (i, bit)


def test_a_baseline_logs_schema_record_damaged_is_read_with_its_own_signals(tmp_path: Path) -> None:
    """A log of a controller with signals of its own (the PID baseline: e, edot,
    integral, tau) whose tick schema record has a wrong byte is read with the layout
    its run record names (``joint_signals``), not the sliding-mode family's."""
    from ffotsmc_cli.config import load_experiment
    from ffotsmc_cli.config.overrides import parse_overrides
    from ffotsmc_cli.run import run_experiment

    root = Path(__file__).resolve().parents[1]
    config = root / "configs/siso/paper-fig3.toml"
    exp, text = load_experiment(config, parse_overrides(["run.duration_s=0.2"]))
    path = tmp_path / "pid.mcap"
    run_experiment(exp, text, variant="PID", log_path=path, progress=False)
    data = path.read_bytes()
    sound = read_log(path)
    assert sound.controller_signals == ["e", "edot", "integral", "tau"]
    schema = next((o, n) for o, op, n in _records(data) if op == 0x03)
    target = tmp_path / "flipped.mcap"
    checked = 0
    for i, flipped in _flip_each(data, schema[0], schema[1]):
        if i % 7:  # every seventh byte of the record (both bits): the record is long
            continue
        target.write_bytes(flipped)
        log = read_log(target)
        assert log.samples == sound.samples, (i - schema[0], log.damage)
        np.testing.assert_array_equal(log.data["integral"], sound.data["integral"])
        checked += 1
    assert checked > 20
