"""Logs cut short or damaged: real files written by LogWriter, cut or bit-flipped, read back.

A cut anywhere is a truncation with every complete chunk's ticks; a damaged chunk
(payload, opcode or record length) costs only its own ticks, which ``missing``
names; the end record's sample count is checked against the ticks read.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from test_log import write_log

from ffotsmc_cli.logs import JOINT_SIGNALS, LogWriter, read_log

SAMPLES = 600
CHUNK = 16 * 1024


def layout(data: bytes) -> list[tuple[int, int, int]]:
    """Top-level records of a whole file up to DataEnd: (offset, opcode, end offset)."""
    out = []
    off = 8
    while True:
        op = data[off]
        end = off + 9 + struct.unpack_from("<Q", data, off + 1)[0]
        out.append((off, op, end))
        if op == 0x0F:
            return out
        off = end


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, bytes, list, list[int]]:
    """A whole log, what was written, its bytes, its records, and ticks per chunk."""
    path = tmp_path_factory.mktemp("damage") / "good.mcap"
    src = write_log(path, samples=SAMPLES, chunk_size=CHUNK)
    data = path.read_bytes()
    recs = layout(data)
    # Ticks per chunk, as mcap's own reader sees them.
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as fh:
        ticks = [
            sum(isinstance(r, Message) for r in breakup_chunk(rec)) // 2
            for rec in StreamReader(fh, emit_chunks=True).records
            if isinstance(rec, Chunk)
        ]
    assert sum(ticks) == SAMPLES and len(ticks) > 4
    return path, src, data, recs, ticks


def chunks_of(recs: list) -> list[tuple[int, int]]:
    return [(off, end) for off, op, end in recs if op == 0x06]


def check_values(log, src: dict, keep: np.ndarray) -> None:  # noqa: ANN001
    """The ticks read are exactly the written ticks ``keep`` (a boolean mask over k)."""
    k = np.arange(SAMPLES)[keep]
    assert np.array_equal(log.data["k"], k)
    for i, name in enumerate(JOINT_SIGNALS):
        assert np.array_equal(log.data[name], src["joints"][keep, i, :]), name
    assert np.array_equal(log.data["ee"], src["ee"][keep])


# --- (a) cut anywhere ----------------------------------------------------------------------------


def cut_points(recs: list, size: int) -> list[int]:
    first_chunk = chunks_of(recs)[0][0]
    pts = set()
    for off, _op, end in recs:
        if off >= first_chunk:
            pts.update({off, off + 1, off + 8, off + 9, off + 20, (off + end) // 2, end - 1})
    rng = np.random.default_rng(7)
    pts.update(int(x) for x in rng.integers(first_chunk, size, 40))
    return sorted(p for p in pts if first_chunk <= p < size)


def test_a_file_cut_anywhere_reads_as_truncated_with_every_complete_chunk(good, tmp_path: Path) -> None:
    path, src, data, recs, ticks = good
    chunks = chunks_of(recs)
    data_end = recs[-1][0]
    cut = tmp_path / "cut.mcap"
    for point in cut_points(recs, len(data)):
        cut.write_bytes(data[:point])
        log = read_log(cut)
        complete = sum(t for (off, end), t in zip(chunks, ticks, strict=True) if end <= point)
        assert log.truncated and log.truncation, point
        assert not log.damaged and log.missing == [], (point, log.damage)
        assert log.samples == complete, point
        check_values(log, src, np.arange(SAMPLES) < complete)
        if point <= data_end:
            assert log.valid_bytes <= point
    # Cut inside the summary: every tick and the end record are there, the file is still cut.
    cut.write_bytes(data[: len(data) - 30])
    log = read_log(cut)
    assert log.truncated and "summary" in log.truncation and log.samples == SAMPLES
    assert log.status == "completed" and not log.damaged


def test_a_file_cut_before_its_run_record_is_one_line(good, tmp_path: Path) -> None:
    from ffotsmc_cli.logs import LogError

    _path, _src, data, recs, _ticks = good
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: recs[1][0] + 5])  # inside the run record
    with pytest.raises(LogError, match="cut short before its run record") as exc:
        read_log(cut)
    assert "\n" not in str(exc.value)


# --- (b) a damaged chunk -------------------------------------------------------------------------


def _flip(data: bytes, at: int, bit: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 1 << bit
    return bytes(b)


def damage_cases(recs: list) -> dict[str, tuple[int, int]]:
    """name -> (byte offset, bit) for chunk ``i`` of the file."""
    out = {}
    chunks = chunks_of(recs)
    for which, i in (("first", 0), ("middle", len(chunks) // 2), ("last", len(chunks) - 1)):
        off, end = chunks[i]
        out[f"payload-{which}"] = ((off + end) // 2, 3)
        out[f"opcode-{which}"] = (off, 0)
        out[f"length-low-{which}"] = (off + 1, 0)  # one byte longer or shorter
        out[f"length-high-{which}"] = (off + 6, 2)  # runs past the end of the file
    off, _end = chunks[len(chunks) // 2]
    for bit in range(1, 8):
        out[f"opcode-bit{bit}"] = (off, bit)
    out["length-mid"] = (off + 3, 5)
    out["data-length"] = (off + 9 + 8 + 8 + 8 + 4 + 4 + 3, 1)  # the chunk's own data-length field
    out["compression-name"] = (off + 9 + 8 + 8 + 8 + 4 + 4, 0)
    out["crc-field"] = (off + 9 + 24, 4)
    return out


CASES = [
    *(
        f"{kind}-{which}"
        for kind in ("payload", "opcode", "length-low", "length-high")
        for which in ("first", "middle", "last")
    ),
    *(f"opcode-bit{b}" for b in range(1, 8)),
    "length-mid",
    "data-length",
    "compression-name",
    "crc-field",
]


@pytest.mark.parametrize("case", CASES)
def test_a_damaged_chunk_costs_only_its_own_ticks(good, tmp_path: Path, case: str) -> None:
    path, src, data, recs, ticks = good
    at, bit = damage_cases(recs)[case]
    chunks = chunks_of(recs)
    i = next(j for j, (off, end) in enumerate(chunks) if off <= at < end)
    lo = sum(ticks[:i])
    hi = lo + ticks[i]
    bad = tmp_path / f"{case}.mcap"
    bad.write_bytes(_flip(data, at, bit))
    log = read_log(bad)
    assert log.damaged and log.damage, case
    assert log.missing == [(lo, hi)], (case, log.damage)
    assert f"ticks missing: {lo}-{hi - 1}" in log.damage
    assert log.chunks == len(chunks) - 1
    keep = (np.arange(SAMPLES) < lo) | (np.arange(SAMPLES) >= hi)
    check_values(log, src, keep)
    # The rest of the file is intact: the end record, the run record, not truncated.
    assert log.status == "completed" and log.samples_expected == SAMPLES
    assert not log.truncated and log.meta["name"] == "roundtrip"
    assert log.problems and log.problems[0].startswith("damaged: ")


def test_two_damaged_chunks_and_a_cut(good, tmp_path: Path) -> None:
    """Damage in two places, then the file cut: two missing ranges, and a truncation."""
    _path, src, data, recs, ticks = good
    chunks = chunks_of(recs)
    b = _flip(data, (chunks[1][0] + chunks[1][1]) // 2, 0)
    b = _flip(b, chunks[3][0] + 1, 6)
    b = b[: chunks[5][1] + 3]
    bad = tmp_path / "two.mcap"
    bad.write_bytes(b)
    log = read_log(bad)
    c = np.cumsum([0, *ticks])
    assert log.missing == [(int(c[1]), int(c[2])), (int(c[3]), int(c[4]))]
    assert log.truncated and log.damaged and log.end is None
    ks = np.arange(SAMPLES)
    keep = (ks < c[6]) & ~((ks >= c[1]) & (ks < c[2])) & ~((ks >= c[3]) & (ks < c[4]))
    check_values(log, src, keep)


def test_cli_info_reads_a_damaged_log(good, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from ffotsmc_cli.cli import app

    _path, _src, data, recs, _ticks = good
    chunks = chunks_of(recs)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_flip(data, (chunks[2][0] + chunks[2][1]) // 2, 1))
    res = CliRunner().invoke(app, ["info", str(bad)])
    assert res.exit_code == 0 and "Traceback" not in res.stdout + res.stderr


def test_mcap_stream_reader_stops_at_damage(good, tmp_path: Path) -> None:
    """Why the framing and resynchronisation are ours: mcap's StreamReader ends at the
    first damaged chunk (bad CRC), and after a flipped record length it either reads
    to the end of the file (EndOfFile, as if truncated) or swallows records as padding."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Message
    from mcap.stream_reader import CRCValidationError, StreamReader

    _path, _src, data, recs, _ticks = good
    chunks = chunks_of(recs)
    mid = len(chunks) // 2

    def stream_messages(raw: bytes) -> tuple[int, type | None]:
        import io

        n = 0
        try:
            for rec in StreamReader(io.BytesIO(raw), validate_crcs=True).records:
                n += isinstance(rec, Message)
        except Exception as exc:  # noqa: BLE001 - which exception is the point
            return n, type(exc)
        return n, None

    whole, err = stream_messages(data)
    assert err is None and whole == 2 * SAMPLES
    for raw, expect in (
        (_flip(data, (chunks[mid][0] + chunks[mid][1]) // 2, 3), CRCValidationError),
        (_flip(data, chunks[mid][0] + 4, 7), EndOfFile),  # + 2 GiB: under its record size limit
    ):
        n, err = stream_messages(raw)
        assert err is expect and n < whole
        bad = tmp_path / "x.mcap"
        bad.write_bytes(raw)
        log = read_log(bad)
        assert 2 * log.samples > n and log.missing  # ours reads past the damage


# --- (c) the end record's sample count -----------------------------------------------------------


def test_end_record_sample_count_is_checked(tmp_path: Path) -> None:
    """A writer whose count disagrees with the ticks in the file (here: forced) is flagged."""
    path = tmp_path / "count.mcap"
    w = LogWriter(
        path,
        n_joints=1,
        with_ee=False,
        metadata={"planned_samples": "2500"},
        config_text="",
        start_time_ns=0,
        chunk_size=4096,
    )
    z = np.zeros(1)
    for k in range(1611):
        w.write(k, k * 0.002, [z] * len(JOINT_SIGNALS), None, None, 0.002, 0.0, 0.0, False)
    w.samples = 2500  # what the end record will claim
    w.finish("completed")
    log = read_log(path)
    assert log.samples == 1611 and log.samples_expected == 2500 and log.status == "completed"
    assert log.damaged and "the end record says 2500 samples, 1611 were read" in log.damage
    assert not log.truncated and log.missing == []


def test_whole_log_has_no_problems(good) -> None:
    path, *_ = good
    log = read_log(path)
    assert log.problems == [] and log.missing == [] and log.damage == ""
    assert log.samples_expected == SAMPLES
