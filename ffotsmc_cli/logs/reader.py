"""Reading a run log back: :func:`read_log` -> :class:`RunLog` (numpy arrays per signal).

What the reader promises
------------------------
* A file cut anywhere after the writer's first records (a SIGKILL of the run)
  reads as ``truncated`` with the ticks of every complete chunk.
  End of file inside a record is a truncation; a record that does not decode
  (a chunk failing its CRC or its decompressed size, an impossible opcode or
  length) is damage ("corrupt").
* A damaged chunk does not make the log unreadable: every intact chunk around it
  is read, and :attr:`RunLog.missing` lists the tick ranges (half-open, in sample
  indexes ``k``) that were lost with it. After damage that breaks the record
  framing (a flipped opcode or record length), the reader resynchronises on the
  next offset that holds a complete record of a data-section type and decodes:
  for a chunk, its CRC and decompressed size must match, so a false start inside
  compressed bytes is not taken.
* The end record (metadata ``ffotsmc.end``) says how many ticks were written
  (``samples``) and one past the last sample index (``next_k``); a count that
  differs from the ticks read is flagged (:attr:`RunLog.damaged`, with the reason
  in :attr:`RunLog.damage`), never silently accepted.
* Bad input never hangs and never eats memory: only regular files are read
  (a FIFO or ``/dev/zero`` is refused before reading), the file is mapped rather
  than copied, a chunk is decompressed to at most its declared size, which is
  bounded, and metadata of the wrong type is a :class:`LogError` with one line.

What the ``mcap`` library does here, and what it cannot
------------------------------------------------------
The record bodies are decoded by the library's record classes
(``mcap.records.Header/Schema/Channel/Chunk/Metadata/Attachment.read`` over a
``ReadDataStream``), and the records inside a chunk by
``mcap.stream_reader.breakup_chunk``. Three parts stay hand-written:

* The top-level framing (opcode, length) and the resynchronisation. mcap's
  ``StreamReader`` (and ``make_reader``, which falls back to it without a summary)
  is a generator that ends at its first exception, without the offset it
  reached, so nothing after a damaged record can be read; and after a flipped
  record length it silently skips the bytes as "padding" or reads to the end of
  the file and raises ``EndOfFile``, which makes damage look like a truncation.
  Shown by ``test_log_damage.py::test_mcap_stream_reader_stops_at_damage``.
* The chunk decompression: the library's LZ4 path has no bound on the output
  size, so a crafted chunk could expand far beyond its declared size. Here the
  output is capped at the declared ``uncompressed_size`` (itself at most
  :data:`MAX_CHUNK_BYTES`) before the CRC is checked.
  Shown by ``test_log_badinput.py::test_a_decompression_bomb_is_not_expanded``.
* On a bad CRC the library raises ``CRCValidationError`` (a ``ValueError``);
  EOF inside a record is ``mcap.exceptions.EndOfFile`` only when a read returns
  nothing (a short read returns short bytes and fails later in ``struct``).
  Neither is the reader's answer, so both are mapped here: the record's bounds
  are checked before it is decoded, a field may not run past its record
  (:class:`_ExactBytes`), and a decoder that does not consume its record exactly
  is damage. Shown by ``test_log_damage.py::test_a_damaged_chunk_costs_only_its_own_ticks``
  (the ``length-low-*`` and ``data-length`` cases: without the check, a chunk one
  byte short decodes from the bytes after it).
"""

from __future__ import annotations

import io
import json
import math
import mmap
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.files import open_regular
from ffotsmc_cli.logs.integrity import CHECKSUM_KEY, MAX_ATTACHMENT_RECORD, META_RUN_COPY, sealed_ok
from ffotsmc_cli.logs.schema import (  # noqa: I001
    LogError,
    CDR_LE_HEADER,
    CONFIG_ATTACHMENT,
    EE_SIGNALS,
    CONTROLLER_REQUIRED,
    DEFAULT_CONTROLLER_SIGNALS,
    LOOP_SIGNALS,
    MAX_ARRAY_LENGTH,
    MAX_SCHEMA_BYTES,
    MCAP_MAGIC,
    META_END,
    META_RUN,
    TICK_SCHEMA,
    TICK_TOPIC,
    TIMING_SIGNALS,
    schema_dtype,
    joint_signal_names,
    tick_schema,
)


#: Largest uncompressed chunk accepted: twice the largest ``[log] chunk_size_bytes``
#: (a chunk ends with the tick that crosses the size, so it may exceed it a little).
MAX_CHUNK_BYTES = 128 * 1024 * 1024
#: Largest top-level record other than a chunk or an attachment (metadata, schema, channel).
#: An attachment may be as large as the writer attaches (``logs/integrity.py``).
MAX_RECORD_BYTES = 16 * 1024 * 1024


@dataclass
class RunLog:
    """A log loaded into numpy arrays."""

    path: Path
    meta: dict[str, str]
    end: dict[str, str] | None
    config_text: str | None
    truncated: bool
    data: dict[str, NDArray[Any]] = field(repr=False)
    schema_text: str = ""
    topic_counts: dict[str, int] = field(default_factory=dict)
    #: topic -> schema name.
    topic_schemas: dict[str, str] = field(default_factory=dict)
    #: The MCAP header's profile and library fields.
    profile: str = ""
    library: str = ""
    file_size: int = 0
    #: Offset just after the last record read (the end-of-data record of a whole
    #: file, the cut of a truncated one).
    valid_bytes: int = 0
    #: Intact chunks read.
    chunks: int = 0
    #: Why reading stopped early, for a truncated file ("" otherwise).
    truncation: str = ""
    #: Tick ranges ``[start, stop)`` of sample indexes lost to damage (not to a
    #: truncation at the end of the file), in file order.
    missing: list[tuple[int, int]] = field(default_factory=list)
    #: True when a record was damaged or the end record's sample count disagrees
    #: with the ticks read; :attr:`damage` says what, in one line.
    damaged: bool = False
    damage: str = ""
    #: The sample count of the end record (``None`` without an end record).
    samples_expected: int | None = None
    #: Attachments other than the config (the run's input files), name -> bytes.
    attachments: dict[str, bytes] = field(default_factory=dict, repr=False)

    @property
    def samples(self) -> int:
        return int(self.data["k"].size)

    @property
    def n_joints(self) -> int:
        return int(self.meta.get("n_joints", self.data["x"].shape[1] if self.samples else 0))

    @property
    def joint_names(self) -> list[str]:
        return json.loads(self.meta.get("joint_names", "[]")) or [
            f"joint{j + 1}" for j in range(self.n_joints)
        ]

    @property
    def revolute(self) -> list[bool]:
        return json.loads(self.meta.get("revolute", "[]")) or [True] * self.n_joints

    @property
    def variant(self) -> str:
        return self.meta.get("variant", "?")

    @property
    def status(self) -> str:
        if self.end is not None:
            return self.end.get("status", "?")
        return "truncated" if self.truncated else "unknown"

    @property
    def problems(self) -> list[str]:
        """One line per way the file is incomplete (truncation, damage), for reports."""
        out = []
        if self.damaged:
            out.append(f"damaged: {self.damage}")
        if self.truncated:
            out.append(f"truncated: {self.truncation}")
        return out

    @property
    def joint_signals(self) -> list[str]:
        """The per-joint signals of the ticks, in message order (the loop's, then the controller's)."""
        n = self.n_joints
        return [k for k in self.data if k not in ("k", "t", "ee", "ee_d") and self.data[k].shape[1:] == (n,)]

    @property
    def controller_signals(self) -> list[str]:
        """The joint signals the run's controller logged (after the loop's own)."""
        return [s for s in self.joint_signals if s not in LOOP_SIGNALS]

    @property
    def has_ee(self) -> bool:
        return "ee" in self.data

    @property
    def sample_time_s(self) -> float:
        try:
            return float(self.meta.get("sample_time_s", "nan"))
        except ValueError:
            return math.nan

    @property
    def duration_s(self) -> float:
        """Control time covered by the samples (samples x h)."""
        h = self.sample_time_s
        if math.isfinite(h):
            return self.samples * h
        t = self.data["t"]
        return float(t[-1] - t[0]) if t.size else 0.0


# --- one pass over the records ------------------------------------------------------------------

_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x07, 0x09, 0x0C, 0x0F
#: Where the reader may pick up again after damage: the records our writer puts in the
#: data section after its header. The lookahead matches an opcode and a length below
#: 4 GiB, which rules out most offsets before anything is decoded.
_RESYNC = re.compile(rb"(?=[\x03\x04\x06\x07\x09\x0c\x0f][\x00-\xff]{4}\x00\x00\x00\x00)", re.DOTALL)


class _Damaged(Exception):
    """A complete record that does not decode; the framing after it is in doubt."""


class _BadChunk(_Damaged):
    """A chunk whose framing is sound but whose content fails its checks (CRC, size)."""


class _ExactBytes(io.BytesIO):
    """A record body that refuses short reads: the library's ``ReadDataStream`` returns
    whatever a read gives, so a length field pointing past the record would otherwise
    decode as the bytes that happen to be there."""

    def read(self, n: int | None = -1) -> bytes:
        data = super().read(n)
        if n is not None and n >= 0 and len(data) != n:
            raise EOFError(f"field of {n} bytes runs past its record")
        return data


def _decode(cls: Any, body: bytes) -> Any:
    """One record body through the mcap library's decoder, which must consume it exactly."""
    from mcap.data_stream import ReadDataStream

    stream = ReadDataStream(_ExactBytes(body))
    try:
        rec = cls.read(stream)
    except Exception as exc:  # noqa: BLE001 - struct.error, EndOfFile, UnicodeDecodeError ...
        raise _Damaged(f"{cls.__name__} record does not decode ({type(exc).__name__})") from None
    if stream.count != len(body):
        raise _Damaged(f"{cls.__name__} record fields do not fill its length")
    return rec


def _decompress(chunk: Any) -> bytes:
    """The chunk's records, at most its declared size, checked against its CRC."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise _BadChunk(
            f"chunk declares {size} bytes uncompressed (at most {MAX_CHUNK_BYTES}; not decompressed)"
        )
    try:
        if chunk.compression == "lz4":
            d = lz4.frame.LZ4FrameDecompressor()
            records = d.decompress(chunk.data, max_length=size + 1)
        elif chunk.compression == "zstd":
            import zstandard

            records = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size + 1)
        elif chunk.compression == "":
            records = chunk.data
        else:
            raise _BadChunk(f"chunk with unknown compression {chunk.compression[:20]!r}")
    except _BadChunk:
        raise
    except Exception as exc:  # noqa: BLE001 - lz4 and zstd raise their own error types
        raise _BadChunk(f"chunk does not decompress ({type(exc).__name__})") from None
    if len(records) > size:  # a decompression bomb, or a damaged size field: not expanded further
        raise _BadChunk(f"chunk decompresses to more than its declared {size} bytes (not expanded further)")
    if len(records) != size:
        raise _BadChunk("chunk fails its size check")
    if chunk.uncompressed_crc and zlib.crc32(records) != chunk.uncompressed_crc:
        raise _BadChunk("chunk fails its CRC check")
    return records


def _parse(op: int, body: bytes) -> Any:
    """Decode one data-section record (``Header`` excepted); raises :class:`_Damaged`."""
    from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import breakup_chunk

    if op == _OP_CHUNK:
        chunk = _decode(Chunk, body)
        records = _decompress(chunk)
        plain = Chunk(
            compression="",
            data=records,
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            uncompressed_crc=0,
            uncompressed_size=len(records),
        )
        try:
            return breakup_chunk(plain)
        except Exception as exc:  # noqa: BLE001 - a CRC-valid chunk of malformed records
            raise _BadChunk(f"records inside a chunk do not decode ({type(exc).__name__})") from None
    limit = MAX_ATTACHMENT_RECORD if op == _OP_ATTACHMENT else MAX_RECORD_BYTES
    if len(body) > limit:
        raise _Damaged(f"record of {len(body)} bytes (at most {limit} outside chunks)")
    if op == _OP_MESSAGE_INDEX:
        # Not needed to read the file, only to seek in it: the framing is checked, no more.
        if len(body) < 6 or _U32.unpack_from(body, 2)[0] != len(body) - 6 or (len(body) - 6) % 16:
            raise _Damaged("message index record fields do not fill its length")
        return None
    if op == _OP_DATA_END:
        if len(body) != 4:
            raise _Damaged("end-of-data record of the wrong length")
        return None
    if op == _OP_MESSAGE:
        if len(body) < 22:
            raise _Damaged("message record too short")
        from mcap.data_stream import ReadDataStream

        return Message.read(ReadDataStream(_ExactBytes(body)), len(body))
    if op == _OP_ATTACHMENT:
        rec = _decode(Attachment, body)
        crc = _U32.unpack_from(body, len(body) - 4)[0]
        # The library skips the attachment's CRC; ours are written with one.
        if crc and zlib.crc32(body[:-4]) != crc:
            raise _BadChunk("attachment fails its CRC check")
        return rec
    cls = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, _OP_METADATA: Metadata}.get(op)
    if cls is None:
        raise _Damaged(f"record with opcode 0x{op:02x}, which has no place in a log's data section")
    return _decode(cls, body)


class _Scan:
    """What one pass over the file found, in file order."""

    def __init__(self) -> None:
        self.profile = self.library = ""
        self.meta: dict[str, str] | None = None
        #: Whether the run record's seal holds (None: a record without one).
        self.meta_ok: bool | None = None
        self.run_seen = False
        #: Messages of channel ids no channel record names, per id (see ``inner``).
        self.orphans: dict[int, list[bytes]] = {}
        self.end: dict[str, str] | None = None
        self.config_text: str | None = None
        self.attachments: dict[str, bytes] = {}
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.counts: dict[int, int] = {}
        self.tick_cid: int | None = None
        self.ticks: list[bytes] = []
        self.chunks = 0
        self.messages = 0
        #: File order of intact chunks and damage: ("chunk", first tick, ticks) / ("gap", why).
        self.events: list[tuple] = []
        self.damage: list[str] = []
        self.truncation = ""
        self.valid = 0
        self.data_end = False

    def apply(self, op: int, rec: Any) -> None:
        if op == _OP_CHUNK:
            first = len(self.ticks)
            for inner in rec:
                self.inner(inner)
            self.chunks += 1
            self.events.append(("chunk", first, len(self.ticks)))
        elif op == _OP_METADATA:
            if rec.name == META_RUN:
                if self.run_seen:
                    raise LogError(f"two {META_RUN!r} run records")
                self.run_seen = True
                self._run_record(dict(rec.metadata))
            elif rec.name == META_RUN_COPY:
                self._run_record(dict(rec.metadata))
            elif rec.name == META_END:
                if self.end is not None:
                    raise LogError(f"two {META_END!r} end records")
                self.end = dict(rec.metadata)
        elif op == _OP_ATTACHMENT:
            if rec.name == CONFIG_ATTACHMENT and self.config_text is None:
                self.config_text = bytes(rec.data).decode("utf-8", "replace")
            elif rec.name != CONFIG_ATTACHMENT:
                self.attachments.setdefault(rec.name, bytes(rec.data))
        elif op == _OP_DATA_END:
            self.data_end = True
        elif rec is not None:
            self.inner(rec)

    def _run_record(self, values: dict[str, str]) -> None:
        """Keep the first copy of the run record whose seal holds (``logs/integrity.py``):
        a copy whose seal fails is kept only until a sound one comes."""
        ok = sealed_ok(values)
        if self.meta is None or (self.meta_ok is False and ok is not False):
            if self.meta is not None:
                self.damage.append("the run record fails its checksum; its copy is read")
            self.meta, self.meta_ok = values, ok
        elif ok is False:
            self.damage.append("a copy of the run record fails its checksum; the other is read")

    def inner(self, rec: Any) -> None:
        from mcap.records import Channel, Message, Schema

        if isinstance(rec, Message):
            cid = rec.channel_id
            self.counts[cid] = self.counts.get(cid, 0) + 1
            self.messages += 1
            if cid == self.tick_cid:
                self.ticks.append(rec.data)
            elif cid not in self.channels and self.meta is not None:
                # A message of no known channel: the tick channel's record may be the one
                # damaged (its id flipped); kept until the end tells (_tick_channel).
                self.orphans.setdefault(cid, []).append(rec.data)
            elif self.tick_cid is None and self.meta is None and self.messages == 1:
                # Our writer puts its metadata and tick channel before any message;
                # no need to read all of someone else's file to know it is not ours.
                raise _NotOurs
        elif isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
            schema = self.schemas.get(rec.schema_id)
            # The topic, or (if one byte of it is wrong) the schema it carries.
            if self.tick_cid is None and (
                rec.topic == TICK_TOPIC or (schema is not None and schema.name == TICK_SCHEMA)
            ):
                self.tick_cid = rec.id


class _NotOurs(Exception):
    pass


def _resync(buf: Any, start: int) -> tuple[int, int, Any] | None:
    """The next offset from ``start`` that holds a record which decodes (a chunk: with a
    matching CRC and size): (offset, opcode, decoded record), or None."""
    size = len(buf)
    for m in _RESYNC.finditer(buf, start):
        off = m.start()
        length = _U64.unpack_from(buf, off + 1)[0]
        end = off + 9 + length
        if end > size:
            continue
        try:
            return off, buf[off], _parse(buf[off], buf[off + 9 : end])
        except _Damaged:
            continue
    return None


def _walk(buf: Any, scan: _Scan) -> None:
    """Walk the top-level records from after the magic to the end-of-data record."""
    from mcap.records import Header

    size = len(buf)
    off = len(MCAP_MAGIC)
    # The header: the library field says whose file this is.
    if off + 9 <= size and buf[off] == _OP_HEADER:
        length = _U64.unpack_from(buf, off + 1)[0]
        if off + 9 + length <= size:
            try:
                h = _decode(Header, buf[off + 9 : off + 9 + length])
                scan.profile, scan.library = h.profile, h.library
                off += 9 + length
            except _Damaged as exc:
                scan.damage.append(f"at byte {off}: {exc}")
    while True:
        scan.valid = off
        why = ""  # set when the framing breaks at ``off``
        tail = False  # whether the break looks like the end of a cut file
        if off == size:
            scan.truncation = (
                f"file ends after its last complete record at byte {off}, with no end-of-data record"
            )
            return
        if off + 9 > size:
            why, tail = f"file ends inside a record header at byte {off}", True
        elif buf[off] == 0:
            why, tail = f"zero bytes instead of a record from byte {off}", True
        else:
            op = buf[off]
            length = _U64.unpack_from(buf, off + 1)[0]
            end = off + 9 + length
            if end > size:
                why, tail = f"file ends inside a record at byte {off} (record of {length} bytes)", True
            else:
                try:
                    rec = _parse(op, buf[off + 9 : end])
                except _BadChunk as exc:
                    # Sound framing, unusable content: skip just this record.
                    scan.events.append(("gap", f"at byte {off}: {exc}"))
                    scan.damage.append(f"at byte {off}: {exc}")
                    off = end
                    continue
                except _Damaged as exc:
                    why = f"at byte {off}: {exc}"
                else:
                    scan.apply(op, rec)
                    off = end
                    if op == _OP_DATA_END:
                        scan.valid = off
                        return
                    continue
        found = _resync(buf, off + 1)
        if found is None:
            # Nothing decodes after this point: the file ends here, as far as it can be read.
            scan.truncation = why if tail else f"unreadable from byte {off} to the end ({why})"
            if not tail:
                scan.damage.append(why)
            return
        nxt, op, rec = found
        scan.events.append(("gap", why))
        scan.damage.append(f"{why}; read again from byte {nxt}")
        scan.apply(op, rec)
        off = nxt + 9 + _U64.unpack_from(buf, nxt + 1)[0]
        if op == _OP_DATA_END:
            scan.valid = off
            return


# --- checking what the file says ----------------------------------------------------------------

_INT = re.compile(r"[0-9]{1,18}")


def _int_field(p: Path, record: str, values: dict[str, str], key: str, required: bool) -> int | None:
    raw = values.get(key)
    if raw is None:
        if required:
            raise LogError(f"{p}: {record} record has no {key!r} field")
        return None
    if not _INT.fullmatch(raw):
        raise LogError(f"{p}: {record} record: {key} = {raw[:40]!r} is not a whole number")
    return int(raw)


def _json_list(p: Path, values: dict[str, str], key: str, n: int, kind: type) -> None:
    raw = values.get(key)
    if raw is None:
        return
    try:
        v = json.loads(raw)
    except (ValueError, RecursionError):
        raise LogError(f"{p}: run record: {key} is not JSON ({raw[:40]!r})") from None
    if not (isinstance(v, list) and all(isinstance(x, kind) for x in v) and len(v) in (0, n)):
        raise LogError(f"{p}: run record: {key} is not a list of {n} {kind.__name__} values")


def _check_meta(p: Path, meta: dict[str, str]) -> tuple[int, bool]:
    """The run record's fields the reader and the reports rely on; returns (n_joints, with_ee)."""
    n = _int_field(p, "run", meta, "n_joints", required=True)
    assert n is not None
    if not 1 <= n <= MAX_ARRAY_LENGTH:
        raise LogError(f"{p}: run record: n_joints = {n} (1 to {MAX_ARRAY_LENGTH})")
    with_ee = meta.get("with_ee")
    if with_ee not in ("true", "false"):
        raise LogError(f"{p}: run record: with_ee = {str(with_ee)[:40]!r} (true or false)")
    _json_list(p, meta, "joint_names", n, str)
    _json_list(p, meta, "revolute", n, bool)
    _json_list(p, meta, "joint_state_names", n, str)
    _int_field(p, "run", meta, "planned_samples", required=False)
    h = meta.get("sample_time_s")
    if h is not None:
        try:
            ok = math.isfinite(float(h)) and float(h) > 0
        except ValueError:
            ok = False
        if not ok or len(h) > 40:
            raise LogError(f"{p}: run record: sample_time_s = {h[:40]!r} is not a positive number")
    return n, with_ee == "true"


def _controller_signals(p: Path, meta: dict[str, str]) -> tuple[str, ...]:
    """The controller's joint signals the run record names (``joint_signals``; a log
    written before controllers declared theirs has the default layout)."""
    raw = meta.get("joint_signals")
    if raw is None:
        return DEFAULT_CONTROLLER_SIGNALS
    try:
        names = json.loads(raw)
        if not (isinstance(names, list) and all(isinstance(x, str) for x in names)):
            raise ValueError
        return tuple(joint_signal_names(tuple(names[len(LOOP_SIGNALS) :])))[len(LOOP_SIGNALS) :]
    except (ValueError, RecursionError):
        raise LogError(f"{p}: run record: joint_signals is not a valid list of signal names") from None


def _check_schema(p: Path, schema_text: str, n: int, with_ee: bool) -> np.dtype:
    try:
        dtype = schema_dtype(schema_text)
    except LogError as exc:
        raise LogError(f"{p}: {exc}") from None
    joint = (*LOOP_SIGNALS, *CONTROLLER_REQUIRED)
    need = {"k": (), "t": (), **{s: (n,) for s in joint}, **{s: () for s in TIMING_SIGNALS}}
    if with_ee:
        need.update({s: (3,) for s in EE_SIGNALS})
    for name, shape in need.items():
        if name not in dtype.names or dtype[name].shape != shape:
            raise LogError(
                f"{p}: {TICK_SCHEMA} schema has no field {name} of shape {shape} "
                f"(the run record says {n} joints{', with end effector' if with_ee else ''})"
            )
    return dtype


def _missing(scan: _Scan, k: NDArray[Any], next_k: int | None, expected: int | None) -> list[tuple[int, int]]:
    """Tick ranges lost to damage: between the intact chunks on either side of each gap."""
    out: list[tuple[int, int]] = []
    events = scan.events
    for i, ev in enumerate(events):
        if ev[0] != "gap" or (i and events[i - 1][0] == "gap"):
            continue
        prev = next((e for e in reversed(events[:i]) if e[0] == "chunk" and e[2] > e[1]), None)
        after = next((e for e in events[i + 1 :] if e[0] == "chunk" and e[2] > e[1]), None)
        lo = int(k[prev[2] - 1]) + 1 if prev else 0
        if after is not None:
            hi = int(k[after[1]])
        elif next_k is not None:
            hi = next_k
        elif expected is not None:
            # An end record without next_k (older files): the lost ticks were consecutive.
            hi = lo + max(0, expected - k.size)
        else:
            continue  # nothing after the damage says how far it reached
        if hi > lo:
            out.append((lo, hi))
    return out


def read_log(path: str | Path) -> RunLog:
    """Load a run log; a cut file is read up to its cut, a damaged one around the damage.

    Raises :class:`LogError` (one line) for a missing, unreadable or non-regular
    file, a non-MCAP file, an MCAP file that is not an ffotsmc log, one with no
    readable run record, or one whose run record, schema or messages are not
    what the writer writes. A file that stops early (a killed run) is not an error
    (``truncated``), nor is damage that leaves the run record readable
    (``damaged``, ``missing``).
    """
    p = Path(path)
    fh, size = open_regular(p, "log", LogError)
    with fh:
        fd = fh.fileno()
        if size < len(MCAP_MAGIC) or fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogError(f"{p}: not an MCAP file" + (" (empty)" if size == 0 else ""))
        scan = _Scan()
        error = ""
        # mmap: a long hardware log is paged in as it is read, not copied whole. Records
        # are sliced out as bytes, so no view of the mapping outlives this block.
        with mmap.mmap(fd, 0, access=mmap.ACCESS_READ) as mm:
            try:
                _walk(mm, scan)
                footer_ok = mm[size - len(MCAP_MAGIC) :] == MCAP_MAGIC
            except _NotOurs:
                error = _not_ours(p, scan)
            except LogError as exc:
                error = f"{p}: {exc}"
        if error:
            raise LogError(error)
    return _assemble(p, scan, size, footer_ok)


def _assemble(p: Path, scan: _Scan, size: int, footer_ok: bool) -> RunLog:
    if scan.meta is None:
        if scan.damage and scan.library == "ffotsmc":
            raise LogError(f"{p}: corrupt ffotsmc log: no readable run record ({scan.damage[0]})")
        if scan.tick_cid is None and not scan.channels and scan.truncation:
            if scan.library == "ffotsmc":
                raise LogError(f"{p}: ffotsmc log cut short before its run record ({scan.truncation})")
            raise LogError(f"{p}: MCAP file cut short before any ffotsmc data ({scan.truncation})")
        raise LogError(_not_ours(p, scan))
    n, with_ee = _check_meta(p, scan.meta)
    schema_text, dtype, ticks = _ticks(p, scan, n, with_ee)
    good = [d[4:] for d in ticks if len(d) == 4 + dtype.itemsize and d[:4] == CDR_LE_HEADER]
    if len(good) != len(ticks):
        raise LogError(
            f"{p}: corrupt MCAP file ({len(ticks) - len(good)} {TICK_TOPIC} messages "
            f"do not match their schema)"
        )
    arr = np.frombuffer(b"".join(good), dtype=dtype)
    data = {name: arr[name] for name in dtype.names}

    expected = next_k = None
    end = scan.end
    damage = list(scan.damage)
    end_seal = None if end is None else sealed_ok(end)
    if end is not None and (end_seal is False or (end_seal is None and scan.meta_ok)):
        # A wrong byte in the end record (a writer that seals its run record seals its
        # end record too): its counts are not to be trusted (nor refused as a crafted
        # record's would be); the ticks are what they are.
        damage.append("the end record fails its checksum; its sample counts are not used")
        end = {k: v for k, v in end.items() if k not in ("samples", "next_k", CHECKSUM_KEY)}
    elif end is not None:
        expected = _int_field(p, "end", end, "samples", required=False)
        next_k = _int_field(p, "end", end, "next_k", required=False)
        end = {k: v for k, v in end.items() if k != CHECKSUM_KEY}
    missing = _missing(scan, data["k"], next_k, expected)
    if missing:
        damage.append("ticks missing: " + ", ".join(f"{a}-{b - 1}" for a, b in missing))
    if expected is not None and expected != arr.size:
        damage.append(f"the end record says {expected} samples, {arr.size} were read")
    truncation = scan.truncation
    if scan.data_end and not footer_ok and not truncation:
        truncation = "file cut in its summary section (after all of its data)"
    topic_counts = {c.topic: scan.counts.get(cid, 0) for cid, c in scan.channels.items()}
    topic_schemas = {
        c.topic: (scan.schemas[c.schema_id].name if c.schema_id in scan.schemas else "?")
        for c in scan.channels.values()
    }
    return RunLog(
        path=p,
        meta={k: v for k, v in scan.meta.items() if k != CHECKSUM_KEY},  # the seal is the reader's
        end=end,
        config_text=scan.config_text,
        attachments=scan.attachments,
        truncated=bool(truncation),
        data=data,
        schema_text=schema_text,
        topic_counts=topic_counts,
        topic_schemas=topic_schemas,
        profile=scan.profile,
        library=scan.library,
        file_size=size,
        valid_bytes=scan.valid,
        chunks=scan.chunks,
        truncation=truncation,
        missing=missing,
        damaged=bool(damage),
        damage="; ".join(damage),
        samples_expected=expected,
    )


def _names_agree(p: Path, scan: _Scan, dtype: np.dtype, n: int) -> bool:
    """Whether the schema's per-joint fields are the ones a sealed run record names
    (``joint_signals``; True where the record is not sealed or names none)."""
    if not scan.meta_ok or "joint_signals" not in (scan.meta or {}):
        return True
    try:
        names = (*LOOP_SIGNALS, *_controller_signals(p, scan.meta))
    except LogError:
        return True
    return [f for f in dtype.names if dtype[f].shape == (n,) and f not in EE_SIGNALS] == list(names)


def _ticks(p: Path, scan: _Scan, n: int, with_ee: bool) -> tuple[str, np.dtype, list[bytes]]:
    """The tick schema's text, its dtype and the tick messages.

    Normally the schema record of the tick channel. When a byte of the channel's or
    the schema's record is wrong, the layout is rebuilt from the run record (the
    writer's layout for its joints, controller signals and end effector,
    :func:`tick_schema`) and the
    messages are found by their size, provided the file gives a reason to: damage
    already seen, or a run record whose seal holds (a sealed record is the writer's,
    so its own layout is the one its messages have). Otherwise (a crafted file with
    a wrong schema) the mismatch is the error it always was."""
    trusted = bool(scan.meta_ok) or bool(scan.damage)
    ticks = scan.ticks
    why = ""
    recorded: str | None = None
    if scan.tick_cid is not None:
        ch = scan.channels[scan.tick_cid]
        schema = scan.schemas.get(ch.schema_id)
        if schema is None or schema.name != TICK_SCHEMA:
            why = f"{TICK_TOPIC} does not carry {TICK_SCHEMA} messages"
        elif not schema.data or len(schema.data) > MAX_SCHEMA_BYTES:
            why = f"{TICK_SCHEMA} schema of {len(schema.data)} bytes (1 to {MAX_SCHEMA_BYTES})"
        else:
            recorded = bytes(schema.data).decode("utf-8", "replace")
    elif not (scan.truncation or trusted or scan.orphans):
        raise LogError(_not_ours(p, scan))
    text: str | None = None
    if recorded is not None:
        try:
            dtype = _check_schema(p, recorded, n, with_ee)
        except LogError as exc:
            if not trusted:
                raise
            why = str(exc).removeprefix(f"{p}: ")
        else:
            fit = all(len(d) == 4 + dtype.itemsize for d in ticks)
            named = _names_agree(p, scan, dtype, n)
            if not trusted or (fit and named and (ticks or not scan.orphans)):
                return recorded, dtype, ticks
            if fit and not named:
                # A wrong byte in a field's name: the sealed run record's names are the writer's.
                why = f"the {TICK_SCHEMA} schema record names other joint signals than the run record"
                ticks = ticks or []
            if ticks:
                why = f"{TICK_TOPIC} messages do not match their schema record"
            else:
                text = recorded  # a sound schema, but its channel's messages are elsewhere
    elif why and not trusted:
        raise LogError(f"{p}: {why}")
    if text is None:
        text = tick_schema(n, with_ee, _controller_signals(p, scan.meta))
        dtype = _check_schema(p, text, n, with_ee)
    if not ticks:
        # The tick channel's record lost (or its id wrong): the messages of no known
        # channel that have the tick's size and encoding are the ticks.
        size = 4 + dtype.itemsize
        fits = {
            cid: [d for d in msgs if len(d) == size and d[:4] == CDR_LE_HEADER]
            for cid, msgs in scan.orphans.items()
        }
        fits = {cid: msgs for cid, msgs in fits.items() if msgs}
        if fits:
            cid = max(fits, key=lambda c: len(fits[c]))
            ticks = fits[cid]
            why = why or f"no {TICK_TOPIC} channel record names channel {cid}"
    if why:
        scan.damage.append(f"{why}; the ticks are read with the layout of the run record")
    return text, dtype, ticks


def _not_ours(p: Path, scan: _Scan) -> str:
    topics = sorted({c.topic for c in scan.channels.values()})
    who = f"written by {scan.library!r}" if scan.library else "from another program"
    shown = ", ".join(topics[:4]) + (", ..." if len(topics) > 4 else "")
    return (
        f"{p}: an MCAP file {who}, not an ffotsmc run log (no {TICK_TOPIC} topic"
        + (f"; topics: {shown}" if topics else "")
        + ")"
    )
