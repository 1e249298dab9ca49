"""The log writer used inside the 2 ms loop: LogWriter over a hand-written chunked MCAP writer.

Decisions
---------
* Messages are grouped in LZ4-compressed chunks of ``chunk_size`` bytes
  (``[log] chunk_size_bytes``, default 256 KiB uncompressed). The file is written
  with unbuffered ``os.write`` calls, and only when a chunk or a top-level record
  is complete, so each finished chunk is in the operating system as soon as it is
  complete; nothing of the data section waits in a user-space buffer.
* Crash guarantee: a process killed outright (SIGKILL, a crash of the
  interpreter) loses at most the chunk being filled, i.e. at most ``chunk_size``
  bytes of messages, plus the closing records (end status, indexes).
  :func:`ffotsmc_cli.logs.read_log` reads every complete chunk of such a file and
  reports it as truncated. An operating-system crash or power cut can lose more:
  there is no fsync per chunk, which would stall the loop.
* The run metadata, the config attachment, the schemas and the channels are
  written as top-level records before the first chunk (the MCAP spec allows it;
  they are repeated in the summary), so a file killed in its first chunk still
  says what it was and names its topics.
* The file is created with ``O_CREAT | O_EXCL`` unless ``overwrite=True``; an
  existing file raises :class:`FileExistsError` before anything is written. A
  failed or short write raises :class:`OSError` with a one-line message.
* Why not ``mcap.writer.Writer``: the project's rule is to switch to it if it
  keeps the crash guarantee and costs at most 2 us per tick more than this
  writer. It keeps the guarantee only over a stream that is not a ``RawIOBase``
  (it wraps a raw file in a ``BufferedWriter``, whose buffer holds the tail of
  the last chunk), and it writes the schemas and channels into the first chunk
  (a file killed in it names no topics). Its cost per tick is what fails the
  rule: it builds a ``Message`` record object and serialises it field by field
  into a ``BytesIO`` per ``add_message``, two messages per tick, where this writer
  stores the tick's row and numbers (a copy and seven element stores) and fills
  the records of 48 ticks at once, in one compiled call (:func:`_fill_ticks`),
  into a packed numpy record array that spells both MCAP message records; a
  lock-step batch hands it whole blocks of rows (:meth:`LogWriter.write_rows`,
  the same bytes). ``benchmarks/bench_log.py``
  measures both (the numbers are in its output and in ``docs/viewing.md``).
  Every record other than the messages (header, schemas, chunks, indexes,
  summary, footer) is serialised by the ``mcap.records`` classes, so the file
  layout is the library's.
* Chunk compression is LZ4, not zstd: the chunk is compressed inside one tick of
  the 2 ms loop, and LZ4 is the faster codec, so the smaller stall. Both are
  MCAP's well-known compressions, read by Foxglove, Rerun and every MCAP library.
"""

from __future__ import annotations

import errno
import json
import math
import os
import struct
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
from numpy.typing import NDArray

from ffotsmc_cli.jit import kernel, warm_up_with
from ffotsmc_cli.logs.integrity import META_RUN_COPY, seal
from ffotsmc_cli.logs.schema import (
    CDR_LE_HEADER,
    CONFIG_ATTACHMENT,
    END_STATUSES,
    DEFAULT_CONTROLLER_SIGNALS,
    JOINT_STATE_MSGDEF,
    JOINT_STATE_SCHEMA,
    JOINT_STATE_TOPIC,
    LIBRARY,
    MCAP_MAGIC,
    META_END,
    META_RUN,
    TICK_SCHEMA,
    TICK_TOPIC,
    JointStateEncoder,
    joint_signal_names,
    joint_state_names,
    schema_dtype,
    tick_schema,
)


class _UnbufferedFile:
    """The log's output: every ``write`` is an ``os.write`` to the descriptor.

    Nothing waits in a user-space buffer (a BufferedWriter would hold up to 8 KiB,
    i.e. the tail of the last finished chunk, that a SIGKILL would take with it). The
    writer only writes when it finishes a chunk or a top-level record, never per
    message, so this costs nothing in the tick.

    The file is created exclusively (``O_EXCL``) unless ``overwrite``: an existing
    log is never replaced by accident, and the error comes before any byte is
    written. A write that fails (``ENOSPC``, ``EFBIG`` past ``RLIMIT_FSIZE``) or
    writes short twice raises an :class:`OSError` naming the file, and every later
    write raises it again: nothing is appended after a hole, so the file ends on
    the last complete record (or inside the one that failed, which the reader
    reports as a truncation).
    """

    def __init__(self, path: Path, overwrite: bool = False) -> None:
        flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0)
        flags |= os.O_TRUNC if overwrite else os.O_EXCL
        self.path = path
        self._fd = os.open(path, flags, 0o644)
        self._pos = 0
        self._error: OSError | None = None

    def _fail(self, code: int, why: str) -> OSError:
        self._error = OSError(code, f"{why} at byte {self._pos} of the log", str(self.path))
        return self._error

    def write(self, data: bytes | bytearray | memoryview) -> int:
        if self._error is not None:
            raise OSError(self._error.errno, self._error.strerror, self._error.filename)
        view = memoryview(data).cast("B")
        total = len(view)
        short = False
        while view:
            try:
                n = os.write(self._fd, view)
            except OSError as exc:
                raise self._fail(exc.errno or errno.EIO, exc.strerror or str(exc)) from None
            if n < len(view) and (short or n <= 0):
                # A regular file writes short only when it is out of room (a full disk,
                # RLIMIT_FSIZE): the remainder is tried once, whose error is the real one;
                # a second short count is reported as a full disk.
                raise self._fail(errno.ENOSPC, f"short write ({n} of {len(view)} bytes): disk full?")
            short = n < len(view)
            view = view[n:]
            self._pos += n
        return total

    def tell(self) -> int:
        return self._pos

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


#: Most ticks held back before their records are built (LogWriter.write_row).
TICK_BATCH = 48

#: Chunk compression (see the module docstring: the faster codec is the smaller stall).
CHUNK_COMPRESSION = "lz4"


def _compress(records: bytes) -> bytes:
    # lz4.frame is imported with this module: imported on the first chunk flush, its
    # first import would stall that tick of the 2 ms loop by milliseconds.
    if CHUNK_COMPRESSION == "lz4":
        return lz4.frame.compress(records)
    import zstandard

    return zstandard.ZstdCompressor(level=1).compress(records)


_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MSG_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel, entries' byte length


def _tick_dtype(n: int, row_size: int, js: JointStateEncoder) -> np.dtype:
    """One tick's two MCAP message records as a packed numpy dtype: ControlTick (message
    header, CDR header, k, t, the row = joint signals + end effector, timing), then
    JointState (message header, CDR header, stamp, names ..., position, velocity,
    effort). Constant fields (opcodes, lengths, channel ids, the names) are void
    fields filled once."""
    return np.dtype(
        [
            ("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("lt", "<u8"), ("pt", "<u8"),
            ("cdr", "V4"), ("k", "<u8"), ("t", "<f8"), ("row", "<f8", (row_size,)),
            ("period", "<f8"), ("compute", "<f8"), ("age", "<f8"), ("overrun", "u1"),
            ("op2", "u1"), ("len2", "<u8"), ("ch2", "<u2"), ("seq2", "<u4"), ("lt2", "<u8"), ("pt2", "<u8"),
            ("cdr2", "V4"), ("sec", "<i4"), ("nsec", "<u4"), ("prefix", f"V{len(js.prefix)}"),
            ("pos", "<f8", (n,)), ("b1", f"V{len(js.between)}"), ("vel", "<f8", (n,)),
            ("b2", f"V{len(js.between)}"), ("eff", "<f8", (n,)),
        ]
    )  # fmt: skip


#: The fields of a tick's records that change from tick to tick, in the order of the
#: byte offsets :func:`_fill_ticks` takes (the rest is constant, filled once).
_TICK_FIELDS = (
    "seq", "lt", "pt", "k", "t", "row", "period", "compute", "age", "overrun",
    "seq2", "lt2", "pt2", "sec", "nsec", "pos", "vel", "eff",
)  # fmt: skip


@kernel
def _fill_ticks(
    out: np.ndarray,
    c: int,
    ints: np.ndarray,
    ib: np.ndarray,
    fb: np.ndarray,
    rb: np.ndarray,
    at: np.ndarray,
    n8: int,
    tau: int,
) -> None:
    """The records of ``c`` stored ticks into the first ``c`` rows of ``out`` (the block of
    :func:`_tick_dtype` records, as bytes), field by field at the byte offsets ``at``
    of :data:`_TICK_FIELDS`. A stored tick is ``ints`` (k, log time ns, overrun) and,
    as bytes, ``ib`` (the same), ``fb`` (t, period, compute, age as float64) and ``rb``
    (its row: the joint signals of ``n8`` bytes each, then the end effector); ``tau``
    is the byte offset of the torque's signal in the row. Copies of little-endian
    bytes (the writer refuses a big-endian machine): ``seq`` is the low half of k,
    ``sec`` and ``nsec`` the log time's division by 10^9, the joint state's position,
    velocity and effort the row's x, xdot and tau."""
    nb = rb.shape[1]
    for i in range(c):
        o, iv, fv, rv = out[i], ib[i], fb[i], rb[i]
        o[at[0] : at[0] + 4] = iv[0:4]
        o[at[1] : at[1] + 8] = iv[8:16]
        o[at[2] : at[2] + 8] = iv[8:16]
        o[at[3] : at[3] + 8] = iv[0:8]
        o[at[4] : at[4] + 8] = fv[0:8]
        o[at[5] : at[5] + nb] = rv
        o[at[6] : at[6] + 8] = fv[8:16]
        o[at[7] : at[7] + 8] = fv[16:24]
        o[at[8] : at[8] + 8] = fv[24:32]
        o[at[9]] = iv[16]
        o[at[10] : at[10] + 4] = iv[0:4]
        o[at[11] : at[11] + 8] = iv[8:16]
        o[at[12] : at[12] + 8] = iv[8:16]
        ts = ints[i, 1]
        sec = ts // 1_000_000_000
        nsec = ts - sec * 1_000_000_000
        for b in range(4):
            o[at[13] + b] = (sec >> (8 * b)) & 0xFF
            o[at[14] + b] = (nsec >> (8 * b)) & 0xFF
        o[at[15] : at[15] + n8] = rv[0:n8]
        o[at[16] : at[16] + n8] = rv[n8 : 2 * n8]
        o[at[17] : at[17] + n8] = rv[tau : tau + n8]


@kernel
def _stage_ticks(
    rows_blk: np.ndarray,
    ints: np.ndarray,
    flts: np.ndarray,
    i: int,
    rows: np.ndarray,
    compute: np.ndarray,
    ts: np.ndarray,
    frm: int,
    m: int,
    k0: int,
    h: float,
) -> None:
    """Ticks ``k0 ... k0 + m - 1`` stored at ``i ...`` from ``rows[frm:]``, ``compute[frm:]``
    and their log times ``ts[frm:]``, as ``LogWriter.write_row`` stores them: ``t = k * h``,
    no overrun and no feedback age."""
    for j in range(m):
        k = k0 + j
        rows_blk[i + j] = rows[frm + j]
        ints[i + j, 0], ints[i + j, 1], ints[i + j, 2] = k, ts[frm + j], 0
        flts[i + j, 0], flts[i + j, 1], flts[i + j, 2], flts[i + j, 3] = k * h, h, compute[frm + j], 0.0


@warm_up_with
def _warm_up() -> None:
    ints, flts, rows = np.zeros((1, 3), np.int64), np.zeros((1, 4)), np.zeros((1, 3))
    at = np.arange(0, 18 * 12, 12, dtype=np.int64)
    u8 = np.uint8
    _fill_ticks(np.zeros((1, 240), u8), 1, ints, ints.view(u8), flts.view(u8), rows.view(u8), at, 8, 16)
    _stage_ticks(rows, ints, flts, 0, np.zeros((1, 3)), np.zeros(1), np.zeros(1, np.int64), 0, 1, 0, 0.002)


class _ChunkedMcap:
    """A chunked, indexed MCAP file written for a 2 ms loop.

    mcap's own ``Writer`` builds a record object and writes each field to a BytesIO
    per ``add_message`` (see the module docstring for why that is not used); here a
    message of another topic is one struct pack and two appends to the chunk buffer
    (the ticks come in whole blocks, ``LogWriter._flush_ticks``). Everything else (header, schemas,
    chunks, indexes, summary, footer) is serialised by the ``mcap.records``
    classes, so the file layout is the library's. Schemas and channels are
    written as top-level records at the start (allowed by the MCAP spec, and
    repeated in the summary) so that a file cut short in its first chunk still
    names its topics.
    """

    def __init__(
        self, path: Path, chunk_size: int, profile: str, library: str, overwrite: bool = False
    ) -> None:
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

        self._rb = RecordBuilder()
        self._out = _UnbufferedFile(path, overwrite)
        self.chunk_size = int(chunk_size)
        self._schemas: list = []
        self._channels: list = []
        self._chunk_indexes: list = []
        self._attachment_indexes: list = []
        self._metadata_indexes: list = []
        self._counts: dict[int, int] = {}
        self._t0: int | None = None
        self._t1 = 0
        self.chunk_count = 0
        #: The chunk being filled, and per channel its index entries (ts, offset, ts, offset, ...).
        self.chunk = bytearray()
        #: Set by the LogWriter: appends the ticks it holds back to the chunk (before it
        #: is written), and how many bytes they will take.
        self.before_finish: Any = None
        self.pending_bytes: Any = lambda: 0
        self.index: dict[int, list[int]] = {}
        try:
            self._out.write(MCAP_MAGIC)
            self._emit(Header(profile=profile, library=library))
        except BaseException:
            self._out.close()
            raise
        # Warm the compressor once, before any loop runs, so that the first chunk
        # flush (inside a tick) finds it loaded and set up (mcap.records, which that
        # flush also needs, is loaded by the Header import above).
        _compress(bytes(range(256)) * 64)

    def _emit(self, record: Any) -> tuple[int, int]:
        """Write one top-level record now; returns (offset, length)."""
        record.write(self._rb)
        data = self._rb.end()
        offset = self._out.tell()
        self._out.write(data)
        return offset, len(data)

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema

        rec = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(rec)
        self._emit(rec)
        return rec.id

    def channel(self, topic: str, encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        from mcap.records import Channel

        rec = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=encoding,
            schema_id=schema_id,
            metadata=metadata,
        )
        self._channels.append(rec)
        self.index[rec.id] = []
        self._counts[rec.id] = 0
        self._emit(rec)
        return rec.id

    def metadata(self, name: str, values: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        offset, length = self._emit(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def attachment(self, log_time: int, create_time: int, name: str, media_type: str, data: bytes) -> None:
        from mcap.records import Attachment, AttachmentIndex

        offset, length = self._emit(
            Attachment(
                create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
            )
        )
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def add(self, channel_id: int, log_time: int, sequence: int, data: bytes) -> None:
        """Append one message of a topic other than the ticks (``write_raw``, ``add_topic``)."""
        self.add_group((channel_id,), log_time, sequence, (data,))

    def add_group(
        self, channel_ids: Sequence[int], log_time: int, sequence: int, data: Sequence[Any]
    ) -> None:
        """Append messages of one time, one per channel (their records and index entries),
        the chunk finished after the last if it is full."""
        chunk, index, head = self.chunk, self.index, _MSG_HEAD.pack
        for cid, payload in zip(channel_ids, data, strict=True):
            index[cid] += (log_time, len(chunk))
            chunk += head(0x05, 22 + len(payload), cid, sequence, log_time, log_time)
            chunk += payload
        if len(chunk) + self.pending_bytes() >= self.chunk_size:
            self.finish_chunk()

    def finish_chunk(self) -> None:
        """Compress and write the chunk being filled, then its message indexes."""
        from mcap.records import Chunk, ChunkIndex

        if self.before_finish is not None:
            self.before_finish()
        if not self.chunk:
            return
        # Each channel's index entries (log time, offset, ...) as an array: its times'
        # range, and the bytes of its message index below.
        arrays = {cid: np.asarray(e, dtype="<u8") for cid, e in self.index.items() if e}
        if not arrays:  # records without index entries: never written by add()/write()
            raise RuntimeError("log chunk holds records but no message index entries")
        t0 = min(int(a[0::2].min()) for a in arrays.values())
        t1 = max(int(a[0::2].max()) for a in arrays.values())
        with memoryview(self.chunk) as records:  # no copy of the chunk
            compressed = _compress(records)
            crc, size = zlib.crc32(records), len(records)
        start, length = self._emit(
            Chunk(
                compression=CHUNK_COMPRESSION,
                data=compressed,
                message_start_time=t0,
                message_end_time=t1,
                uncompressed_crc=crc,
                uncompressed_size=size,
            )
        )
        offsets: dict[int, int] = {}
        parts = []
        pos = self._out.tell()
        for cid, a in arrays.items():
            body = a.tobytes()
            offsets[cid] = pos
            part = _MSG_INDEX_HEAD.pack(0x07, 6 + len(body), cid, len(body)) + body
            parts.append(part)
            pos += len(part)
        # The chunk is on disk: forget it (in place, the writer holds references to
        # these lists), then write its indexes, which only help seeking.
        for cid, a in arrays.items():
            self._counts[cid] += len(a) // 2
            self.index[cid].clear()
        self.chunk.clear()
        index_bytes = b"".join(parts)
        self._out.write(index_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=start,
                chunk_length=length,
                message_index_offsets=offsets,
                message_index_length=len(index_bytes),
                compression=CHUNK_COMPRESSION,
                compressed_size=len(compressed),
                uncompressed_size=size,
            )
        )
        self._t0 = t0 if self._t0 is None else min(self._t0, t0)
        self._t1 = max(self._t1, t1)
        self.chunk_count += 1

    def close(self) -> None:
        """Last chunk, data end, summary (schemas, channels, statistics, indexes), footer."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        try:
            self.finish_chunk()
            self._emit(DataEnd(data_section_crc=0))
            summary_start = self._out.tell()
            sb = RecordBuilder()
            offsets = []
            groups = (
                (Opcode.SCHEMA, self._schemas),
                (Opcode.CHANNEL, self._channels),
                (
                    Opcode.STATISTICS,
                    [
                        Statistics(
                            message_count=sum(self._counts.values()),
                            schema_count=len(self._schemas),
                            channel_count=len(self._channels),
                            attachment_count=len(self._attachment_indexes),
                            metadata_count=len(self._metadata_indexes),
                            chunk_count=self.chunk_count,
                            message_start_time=self._t0 or 0,
                            message_end_time=self._t1,
                            channel_message_counts=dict(self._counts),
                        )
                    ],
                ),
                (Opcode.CHUNK_INDEX, self._chunk_indexes),
                (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                (Opcode.METADATA_INDEX, self._metadata_indexes),
            )
            for opcode, records in groups:
                begin = sb.count
                for rec in records:
                    rec.write(sb)
                offsets.append(
                    SummaryOffset(
                        group_opcode=opcode, group_start=summary_start + begin, group_length=sb.count - begin
                    )
                )
            summary_offset_start = summary_start + sb.count
            for rec in offsets:
                rec.write(sb)
            summary = sb.end()
            # The footer's CRC covers the summary and the footer's own fields before the CRC.
            crc = zlib.crc32(summary)
            footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
            crc = zlib.crc32(footer_head, crc)
            self._out.write(summary)
            self._emit(
                Footer(
                    summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc
                )
            )
            self._out.write(MCAP_MAGIC)
        finally:
            self._out.close()


class LogWriter:
    """Writes one run to an MCAP file (format: :mod:`ffotsmc_cli.logs.schema`; loss on a crash:
    this module's docstring). ``overwrite=False`` refuses an existing file."""

    def __init__(
        self,
        path: str | Path,
        *,
        n_joints: int,
        with_ee: bool,
        metadata: dict[str, str],
        config_text: str,
        start_time_ns: int,
        chunk_size: int = 256 * 1024,
        overwrite: bool = False,
        attachments: Sequence[tuple[str, str, bytes]] = (),
        controller_signals: Sequence[str] | dict[str, str] = DEFAULT_CONTROLLER_SIGNALS,
    ) -> None:
        if sys.byteorder != "little":  # _fill_ticks copies native bytes into little-endian records
            raise RuntimeError("the log writer needs a little-endian machine")
        self.path = Path(path)
        n = self.n = int(n_joints)
        self.with_ee = with_ee
        #: The per-joint signals of a tick, in order: the loop's, then the controller's.
        self.joint_signals = joint_signal_names(tuple(controller_signals))
        self.schema_text = tick_schema(n, with_ee, controller_signals)
        self.dtype = schema_dtype(self.schema_text)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._start_ns = int(start_time_ns)
        meta = {k: str(v) for k, v in metadata.items()}
        # What the reader needs to rebuild the tick layout if the process dies before
        # its first chunk reaches the file.
        meta.setdefault("n_joints", str(n))
        meta["with_ee"] = "true" if with_ee else "false"
        meta["joint_signals"] = json.dumps(list(self.joint_signals))
        self.joint_state_names = joint_state_names(meta, n)
        meta["joint_state_names"] = json.dumps(self.joint_state_names)
        self._mcap = m = _ChunkedMcap(self.path, chunk_size, "ros2", LIBRARY, overwrite)
        try:
            # Run metadata and config first: a file cut anywhere later still says what it was.
            # The run record is sealed and written twice (logs/integrity.py): one wrong
            # byte in it must not cost the ticks it describes.
            meta = seal(meta)
            m.metadata(META_RUN, meta)
            m.attachment(
                start_time_ns, start_time_ns, CONFIG_ATTACHMENT, "application/toml", config_text.encode()
            )
            for name, media_type, data in attachments:  # the run's input files (run/inputs.py)
                m.attachment(start_time_ns, start_time_ns, name, media_type, data)
            m.metadata(META_RUN_COPY, meta)
            sid = m.schema(TICK_SCHEMA, "ros2msg", self.schema_text.encode())
            self._cid = m.channel(TICK_TOPIC, "cdr", sid, {"n_joints": str(n)})
            js_sid = m.schema(JOINT_STATE_SCHEMA, "ros2msg", JOINT_STATE_MSGDEF.encode())
            self._js_cid = m.channel(JOINT_STATE_TOPIC, "cdr", js_sid, {})
        except BaseException:
            m._out.close()  # the descriptor, not the file: what is written stays
            raise
        self._js = JointStateEncoder(self.joint_state_names)
        self._schema_ids: dict[tuple[str, str, str], int] = {}
        #: The log time (ns) of the last tick written, for messages that go with it.
        self.last_time_ns = self._start_ns
        self.samples = 0
        self._next_k = 0  # one past the last sample index written, for the end record
        self._closed = False
        # Both messages of a tick have a fixed size and layout, so a tick is one record of
        # a packed numpy dtype that spells the two MCAP message records byte for byte
        # (_tick_dtype). The loop only stores the tick's row and numbers
        # (write_row, write_rows); the records of the stored ticks are filled field by
        # field in one compiled call (_flush_ticks, _fill_ticks), and every constant
        # byte is in place from the start.
        self._tau_row = self.joint_signals.index("tau")
        self._block_dtype = _tick_dtype(n, self.row_size, self._js)
        tick_len = 4 + self.dtype.itemsize
        self._tick_record = 31 + tick_len  # 9 (opcode, length) + 22 (channel, seq, times) + payload
        self._pair = self._block_dtype.itemsize
        # Ticks are turned into records in batches of at most TICK_BATCH (and at every
        # chunk end): a whole chunk's ticks at once made the chunk's last tick about
        # 0.5 ms longer, enough to push a wall-clock cycle that waits for its drives'
        # feedback past its period (benchmarks/bench_rt_jitter.py).
        cap = max(1, min(TICK_BATCH, -(-int(chunk_size) // self._pair)))
        blk = self._block = np.zeros(cap, dtype=self._block_dtype)
        blk["op"] = blk["op2"] = 0x05
        blk["len"], blk["ch"] = 22 + tick_len, self._cid
        blk["len2"], blk["ch2"] = 22 + self._js.size, self._js_cid
        for name in ("cdr", "cdr2"):
            blk[name] = np.frombuffer(CDR_LE_HEADER, dtype="V4")[0]
        blk["prefix"] = np.frombuffer(self._js.prefix, dtype=f"V{len(self._js.prefix)}")[0]
        blk["b1"] = blk["b2"] = np.frombuffer(self._js.between, dtype=f"V{len(self._js.between)}")[0]
        #: The stored ticks: row, (k, log time ns, overrun), (t, period, compute, feedback
        #: age); and, for _fill_ticks, their bytes and the fields' byte offsets.
        self._rows_blk = np.zeros((cap, self.row_size))
        self._ints = np.zeros((cap, 3), dtype=np.int64)
        self._flts = np.zeros((cap, 4))
        self._int_rows, self._flt_rows = list(self._ints), list(self._flts)
        u8 = np.uint8
        self._bytes = (
            blk.view(u8).reshape(cap, self._pair), self._ints, self._ints.view(u8), self._flts.view(u8),
            self._rows_blk.view(u8),
            np.array([self._block_dtype.fields[f][1] for f in _TICK_FIELDS], dtype=np.int64), 8 * n,
            8 * n * self._tau_row,
        )  # fmt: skip
        self._fill = 0
        self._idx_tick = m.index[self._cid]
        self._idx_js = m.index[self._js_cid]
        m.before_finish = self._flush_ticks
        m.pending_bytes = lambda: self._fill * self._pair

    @property
    def row_size(self) -> int:
        """Float64 values of one tick's row for :meth:`write_row`: the :attr:`joint_signals`
        (n each, in order), then the end effector and its reference (3 each) when
        the log has them."""
        return self.n * len(self.joint_signals) + (6 if self.with_ee else 0)

    def write(
        self,
        k: int,
        t: float,
        joints: Sequence[NDArray[np.float64]],
        ee: NDArray[np.float64] | None,
        ee_d: NDArray[np.float64] | None,
        period_s: float,
        compute_s: float,
        feedback_age_s: float,
        overrun: bool,
        log_time_ns: int | None = None,
    ) -> None:
        """Append one tick (both topics). ``joints`` are the :attr:`joint_signals` arrays, in
        order; ``ee``, ``ee_d`` None or 3 values each (None is logged as NaN). Builds
        the row of :meth:`write_row`, which the 2 ms loop fills in place instead."""
        parts = [np.asarray(a, dtype=np.float64).reshape(-1) for a in joints]
        if self.with_ee:
            for e in (ee, ee_d):
                e = np.full(3, math.nan) if e is None else np.asarray(e, dtype=np.float64).reshape(-1)
                parts.append(e)
        row = np.concatenate(parts) if parts else np.empty(0)
        if row.size != self.row_size or (self.with_ee and (parts[-1].size != 3 or parts[-2].size != 3)):
            raise ValueError(
                f"expected {len(self.joint_signals)} arrays of {self.n} values"
                + (" and two end-effector positions of 3" if self.with_ee else "")
                + f", got {row.size} values"
            )
        self.write_row(k, t, row, period_s, compute_s, feedback_age_s, overrun, log_time_ns)

    def write_row(
        self,
        k: int,
        t: float,
        row: NDArray[np.float64],
        period_s: float,
        compute_s: float,
        feedback_age_s: float,
        overrun: bool,
        log_time_ns: int | None = None,
    ) -> None:
        """Append one tick (both topics) from its row (:attr:`row_size` contiguous float64:
        the joint signals, then ee and ee_d): the loop's path, a few Python operations
        per tick (``benchmarks/bench_log.py``)."""
        i = self._fill
        try:
            self._rows_blk[i] = row
        except ValueError:
            raise ValueError(
                f"a tick row has {self.row_size} float64 values, got shape {np.shape(row)}"
            ) from None
        ts = self._start_ns + round(t * 1e9) if log_time_ns is None else int(log_time_ns)
        r = self._int_rows[i]  # a row's own view: three element stores, cheaper than one of a tuple
        r[0], r[1], r[2] = k, ts, 1 if overrun else 0
        r = self._flt_rows[i]
        r[0], r[1], r[2], r[3] = t, period_s, compute_s, feedback_age_s
        self._fill = i + 1
        self.samples += 1
        self._next_k = k + 1
        self.last_time_ns = ts
        m = self._mcap
        if len(m.chunk) + (i + 1) * self._pair >= m.chunk_size:
            m.finish_chunk()
        elif i + 1 == self._block.shape[0]:
            self._flush_ticks()

    def write_rows(
        self,
        k0: int,
        rows: NDArray[np.float64],
        period_s: float,
        compute_s: NDArray[np.float64],
        log_times_ns: NDArray[np.int64] | None = None,
    ) -> None:
        """Append ticks ``k0``, ``k0 + 1``, ... from ``rows`` (one :attr:`row_size` row
        each) with their ``compute_s``: the file :meth:`write_row` writes for those ticks
        at ``t = k * period_s``, no overrun and no feedback age, byte for byte
        (``tests/test_log_writer.py``), but a few numpy operations per slice of ticks
        instead of a Python call per tick. A lock-step batch's path (``run/batch.py``).
        ``log_times_ns``: the ticks' :meth:`log_times`, where the caller has them."""
        rows = np.ascontiguousarray(rows, dtype=np.float64)
        compute_s = np.ascontiguousarray(compute_s, dtype=np.float64)
        m = rows.shape[0]
        if rows.ndim != 2 or rows.shape[1] != self.row_size or np.shape(compute_s) != (m,):
            raise ValueError(
                f"tick rows of {self.row_size} float64 values and one compute time each, "
                f"got {np.shape(rows)} and {np.shape(compute_s)}"
            )
        mc, cap, pair, done = self._mcap, self._block.shape[0], self._pair, 0
        ts = self.log_times(k0, k0 + m, period_s) if log_times_ns is None else log_times_ns
        if np.shape(ts) != (m,):
            raise ValueError(f"{m} tick rows, {np.shape(ts)} log times")
        while done < m:
            i = self._fill
            # The rows until write_row's next flush: the chunk is full, or the block is.
            full = max(i + 1, -(-(mc.chunk_size - len(mc.chunk)) // pair))
            take = min(full, cap) - i
            take = min(take, m - done)
            _stage_ticks(
                self._rows_blk, self._ints, self._flts, i, rows, compute_s, ts, done, take, k0 + done,
                float(period_s),
            )  # fmt: skip
            self.last_time_ns = int(ts[done + take - 1])
            self._fill = i + take
            done += take
            self.samples += take
            self._next_k = k0 + done
            if len(mc.chunk) + self._fill * pair >= mc.chunk_size:
                mc.finish_chunk()
            elif self._fill == cap:
                self._flush_ticks()

    def _flush_ticks(self) -> None:
        """The stored ticks into the chunk: their records filled in one compiled call
        (:func:`_fill_ticks`), then their message index entries (the chunk's
        ``before_finish``)."""
        c = self._fill
        if not c:
            return
        out, ints, ib, fb, rb, at, n8, tau = self._bytes
        _fill_ticks(out, c, ints, ib, fb, rb, at, n8, tau)
        ts = ints[:c, 1]
        chunk = self._mcap.chunk
        off = len(chunk) + np.arange(c, dtype=np.int64) * self._pair
        chunk += out[:c].data
        self._idx_tick += np.column_stack([ts, off]).ravel().tolist()
        self._idx_js += np.column_stack([ts, off + self._tick_record]).ravel().tolist()
        self._fill = 0

    def add_channel(
        self,
        topic: str,
        schema_name: str,
        schema_text: str,
        *,
        schema_encoding: str = "ros2msg",
        message_encoding: str = "cdr",
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Register a topic of one's own (any time before its first message); returns the
        channel id for :meth:`write_raw`. A schema with the same name, encoding and text
        is written once and shared. The records go out at once, as top-level records
        before the chunk that will hold the topic's messages, so the crash guarantee
        holds for these topics too."""
        if self._closed:
            raise ValueError("log already finished")
        key = (schema_name, schema_encoding, schema_text)
        sid = self._schema_ids.get(key)
        if sid is None:
            sid = self._schema_ids[key] = self._mcap.schema(
                schema_name, schema_encoding, schema_text.encode()
            )
        return self._mcap.channel(topic, message_encoding, sid, dict(metadata or {}))

    def write_raw(self, channel: int, log_time_ns: int, payload: bytes, sequence: int = 0) -> None:
        """Append one already-encoded message (with its CDR header, for ``cdr``) to a channel
        of :meth:`add_channel`, into the same chunks as the ticks."""
        if self._closed:
            raise ValueError("log already finished")
        self._mcap.add(channel, int(log_time_ns), sequence & 0xFFFFFFFF, payload)

    def write_raws(
        self, channels: Sequence[int], log_time_ns: int, payloads: Sequence[Any], sequence: int = 0
    ) -> None:
        """:meth:`write_raw` of one message per channel at one time (a tick's topics)."""
        if self._closed:
            raise ValueError("log already finished")
        self._mcap.add_group(channels, int(log_time_ns), sequence & 0xFFFFFFFF, payloads)

    def log_times(self, k0: int, k1: int, period_s: float) -> NDArray[np.int64]:
        """The log times (ns) :meth:`write_rows` gives ticks ``k0 ... k1 - 1``: ``t = k * period_s``
        in ns, rounded half to even as :meth:`write_row` rounds it."""
        t = np.arange(k0, k1, dtype=np.int64) * float(period_s)
        return self._start_ns + np.rint(t * 1e9).astype(np.int64)

    def add_topic(self, topic: str, schema_name: str, msgdef: str) -> Any:
        """:meth:`add_channel` for a ros2msg/CDR topic, returning its
        ``add(log_time_ns, sequence, cdr_bytes)`` (e.g. ``logs/can_frames.py``'s raw CAN frames)."""
        import functools

        return functools.partial(self._mcap.add, self.add_channel(topic, schema_name, msgdef))

    def finish(self, status: str, reason: str = "", extra: dict[str, Any] | None = None) -> None:
        """Write how the run ended and close the file (idempotent)."""
        if self._closed:
            return
        if status not in END_STATUSES:
            raise ValueError(f"unknown end status {status!r}")
        end = {"status": status, "reason": reason, "samples": str(self.samples), "next_k": str(self._next_k)}
        for key, value in (extra or {}).items():
            end[key] = value if isinstance(value, str) else json.dumps(value)
        try:
            # The tick data first: if closing fails half-way, the samples are on disk.
            self._mcap.finish_chunk()
            self._mcap.metadata(META_END, seal(end))  # sealed as the run record (integrity.py)
        finally:
            self._closed = True
            self._mcap.close()
