"""MCAP run logs: one file per run, every control tick, readable by generic tools.

Format
------
* Topic ``/ffotsmc/tick``, schema ``ffotsmc_msgs/msg/ControlTick`` (encoding
  ``ros2msg``), messages in ROS 2 CDR (``cdr``, little endian). The schema text in
  the file is the whole description: Foxglove, Rerun's MCAP importer and any
  ros2msg decoder read it with no code of ours. All fields are float64 arrays of
  fixed length (n_joints), float64/uint64 scalars and one trailing uint8, so the
  CDR payload is the 4-byte encapsulation header followed by the values in
  order, with no padding. See :func:`tick_schema` for the field list.
* Topic ``/joint_states``, schema ``sensor_msgs/msg/JointState`` (ros2msg, CDR):
  the same tick's measured position, velocity and applied torque under the
  robot's URDF joint names, so tools that know the message work unchanged
  (Rerun's MCAP importer turns it into per-joint series; Foxglove's panels and
  ``ros2 bag play`` into robot_state_publisher take it as any ROS 2 recording).
  ROS 2's own message was chosen over ``foxglove.JointStates`` because it keeps
  the file in one encoding family (ros2msg/CDR, the ``ros2`` profile), which
  every consumer of the first topic already decodes, and because ROS tooling
  accepts it.
* Message ``log_time`` is the run's start (UTC, ns) plus the control time, so a
  simulated run replays on robot time and a hardware run on wall-clock time.
* Attachment ``config.toml``: the experiment file exactly as run.
* Metadata ``ffotsmc``: package version, git revision, variant, sample time,
  joint names and kinds, config name, and what the backend adds (``urdf``,
  ``urdf_joint_names``, ``end_effector_link``); metadata ``ffotsmc.end``: how the
  run ended (``completed``, ``interrupted``, ``diverged``, ``safety_stop``,
  ``crashed``: an unexpected error in the loop) and why.
  The ``ffotsmc`` record is written before the first chunk, so even a run killed
  in its first chunk leaves a file that says what it was.

Loss on a crash
---------------
Messages are grouped in LZ4-compressed chunks of ``chunk_size`` bytes
(``[log] chunk_size_bytes``, default 256 KiB uncompressed: a tick of the 7-joint
arm with an end effector is 1263 bytes of records on both topics, so a chunk is
208 ticks = 0.416 s of control time; a 1-joint tick is 295 bytes, 889 ticks =
1.78 s). The
file is written with unbuffered ``os.write`` calls, so each finished chunk is
in the operating system as soon as it is complete; nothing of the data section
waits in a user-space buffer. A process killed outright (SIGKILL, a crash of
the interpreter) therefore loses at most the chunk being filled, i.e. at most
``chunk_size`` bytes of messages, plus the closing records (end status,
indexes). :func:`read_log` reads every complete chunk of such a file and
reports it as truncated. (An operating-system crash or power cut can lose more:
there is no fsync per chunk, which would cost milliseconds in the loop.)
"""

from __future__ import annotations

import json
import math
import mmap
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
from numpy.typing import NDArray

TICK_TOPIC = "/ffotsmc/tick"
TICK_SCHEMA = "ffotsmc_msgs/msg/ControlTick"
JOINT_STATE_TOPIC = "/joint_states"
JOINT_STATE_SCHEMA = "sensor_msgs/msg/JointState"
META_RUN = "ffotsmc"
META_END = "ffotsmc.end"
CONFIG_ATTACHMENT = "config.toml"
CDR_LE_HEADER = b"\x00\x01\x00\x00"
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The MCAP header's ``library`` field of our files.
LIBRARY = "ffotsmc"

#: Per-joint signals of every tick, in message order, with their meaning.
JOINT_SIGNALS: dict[str, str] = {
    "x": "measured joint position (rad or m)",
    "xdot": "measured joint velocity",
    "x_d": "desired position",
    "xdot_d": "desired velocity",
    "xddot_d": "desired acceleration",
    "e": "tracking error x - x_d, eq. (5)",
    "s": "sliding variable, eq. (18)",
    "u": "equivalent control input u, eq. (27)",
    "tau": "applied torque (N m) or force (N), eq. (14), after limits",
    "x1_hat": "SPO position estimate, eq. (16)",
    "x2_hat": "SPO velocity estimate, eq. (16)",
    "x3_hat": "SPO third state, eq. (16)",
    "psi_hat": "SPO perturbation estimate, eq. (16)",
}
#: Cartesian signals, present when the backend knows the end effector.
EE_SIGNALS: dict[str, str] = {
    "ee": "actual end-effector position in the base frame (m)",
    "ee_d": "desired end-effector position (m)",
}
TIMING_SIGNALS: dict[str, str] = {
    "period_s": "time since the previous tick (s)",
    "compute_s": "controller compute time of this tick (s)",
    "feedback_age_s": "age of the oldest joint feedback used (s; 0 in simulation)",
}

END_STATUSES = ("completed", "interrupted", "diverged", "safety_stop", "crashed")


class LogError(ValueError):
    """A log file that cannot be read; the message is one line for the user."""


def tick_schema(n_joints: int, with_ee: bool) -> str:
    """ros2msg text of ControlTick for ``n_joints`` joints."""
    lines = [
        "# One control tick of ffotsmc (the controller of eqs. (18), (27), (14) and the SPO (16)).",
        "# Joint quantities: rad, rad/s, rad/s^2 for revolute joints; torque in N m.",
        "uint64 k  # sample index since the start of the run",
        "float64 t  # control time since the start of the run (s)",
    ]
    for name, doc in JOINT_SIGNALS.items():
        lines.append(f"float64[{n_joints}] {name}  # {doc}")
    if with_ee:
        for name, doc in EE_SIGNALS.items():
            lines.append(f"float64[3] {name}  # {doc}")
    for name, doc in TIMING_SIGNALS.items():
        lines.append(f"float64 {name}  # {doc}")
    lines.append("uint8 overrun  # 1 if this tick missed its deadline")
    return "\n".join(lines) + "\n"


#: sensor_msgs/msg/JointState with its dependencies, in the concatenated form
#: ROS 2 tools write into MCAP files (definitions separated by ``=`` lines and
#: ``MSG:`` headers), so a decoder needs nothing but this text.
JOINT_STATE_MSGDEF = """\
# The state of a set of torque-controlled joints (ROS 2 sensor_msgs/msg/JointState).
# Written by ffotsmc: position = measured x, velocity = measured xdot, effort = applied tau.
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def _align(offset: int, n: int) -> int:
    return (offset + n - 1) // n * n


class JointStateEncoder:
    """CDR (XCDR1, little endian) encoder of sensor_msgs/msg/JointState for fixed names.

    Everything but the stamp and the three float64 arrays is the same in every
    message, so it is serialised once here: a message is then one struct pack,
    a join of the three arrays' bytes. CDR aligns each primitive to its size, counted
    from the end of the 4-byte encapsulation header; with a fixed number of
    fixed names every padding is fixed too.
    """

    def __init__(self, names: Sequence[str]) -> None:
        n = len(names)
        self.n = n
        body = bytearray(struct.pack("<iI", 0, 0))  # stamp, filled per message
        body += struct.pack("<I", 1) + b"\x00"  # frame_id = "" (length includes NUL)
        body += bytes(_align(len(body), 4) - len(body))
        body += struct.pack("<I", n)
        for name in names:
            raw = name.encode("utf-8")
            body += bytes(_align(len(body), 4) - len(body))
            body += struct.pack("<I", len(raw) + 1) + raw + b"\x00"
        body += bytes(_align(len(body), 4) - len(body))
        body += struct.pack("<I", n)  # position count
        pad = _align(len(body), 8) - len(body)
        body += bytes(pad)
        self.prefix = bytes(body[8:])  # after the stamp, up to the position values
        # After n float64 the offset is a multiple of 8: count (4) + 4 padding bytes.
        self.between = struct.pack("<I", n) + bytes(4)
        self._stamp = struct.Struct("<iI")
        self.size = 4 + len(body) + 3 * 8 * n + 2 * 8

    def encode(self, stamp_ns: int, position: bytes, velocity: bytes, effort: bytes) -> bytes:
        """One CDR payload (with its encapsulation header); the arrays as n little-endian float64."""
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return b"".join(
            (
                CDR_LE_HEADER,
                self._stamp.pack(sec, nsec),
                self.prefix,
                position,
                self.between,
                velocity,
                self.between,
                effort,
            )
        )


_TYPES = {"float64": "<f8", "uint64": "<u8", "uint8": "u1", "int32": "<i4", "float32": "<f4"}
_FIELD = re.compile(r"^\s*(\w+)(?:\[(\d+)\])?\s+(\w+)\s*(?:#.*)?$")


def schema_dtype(schema_text: str) -> np.dtype:
    """numpy dtype of a ControlTick CDR payload (after the 4-byte header).

    Only the fixed-size subset this module writes is accepted; alignment is
    checked, so the packed dtype equals the CDR layout.
    """
    fields: list[tuple] = []
    offset = 0
    for raw in schema_text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _FIELD.match(line)
        if not m or m.group(1) not in _TYPES:
            raise LogError(f"unsupported field in {TICK_SCHEMA} schema: {raw.strip()!r}")
        typ, count, name = m.group(1), m.group(2), m.group(3)
        dt = np.dtype(_TYPES[typ])
        if offset % dt.itemsize:
            raise LogError(f"schema field {name} is not CDR-aligned")
        if count is None:
            fields.append((name, dt))
            offset += dt.itemsize
        else:
            fields.append((name, dt, (int(count),)))
            offset += dt.itemsize * int(count)
    return np.dtype(fields)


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


def joint_state_names(metadata: dict[str, str], n_joints: int) -> list[str]:
    """Names for /joint_states: the URDF's joint names when the backend gave them
    (Foxglove matches JointState names against the URDF), else the run's joint names."""
    for key in ("urdf_joint_names", "joint_names"):
        try:
            names = json.loads(metadata.get(key, "") or "null")
        except (TypeError, ValueError):
            continue
        if isinstance(names, list) and len(names) == n_joints and all(isinstance(s, str) for s in names):
            return names
    return [f"joint{j + 1}" for j in range(n_joints)]


class _UnbufferedFile:
    """The log's output: every ``write`` is an ``os.write`` to the descriptor.

    Nothing waits in a user-space buffer (a BufferedWriter would hold up to 8 KiB,
    i.e. several small compressed chunks, that a SIGKILL would take with it). The
    writer only writes when it finishes a chunk or a top-level record, never per
    message, so this costs nothing in the tick.
    """

    def __init__(self, path: Path) -> None:
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)
        self._fd = os.open(path, flags, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data).cast("B")
        total = len(view)
        while view:
            view = view[os.write(self._fd, view) :]
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


#: Chunk compression. LZ4 compresses a 256 KiB chunk of the loop's doubles in about
#: 0.12 ms (ratio 1.4); zstd level 1 needs 0.5 ms for 1.5. The chunk is compressed inside
#: one tick of the 2 ms loop, so the faster codec is the smaller stall. Both are MCAP's
#: well-known compressions, read by Foxglove, Rerun and every MCAP library.
CHUNK_COMPRESSION = "lz4"


def _compress(records: bytes) -> bytes:
    # lz4.frame is imported with this module: imported on the first chunk flush, it
    # stalled that tick of the 2 ms loop by 1.5-6 ms.
    if CHUNK_COMPRESSION == "lz4":
        return lz4.frame.compress(records)
    import zstandard

    return zstandard.ZstdCompressor(level=1).compress(records)


_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MSG_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel, entries' byte length


class _ChunkedMcap:
    """A chunked, indexed MCAP file written for a 2 ms loop.

    mcap's own ``Writer`` spends about 5 us of Python per ``add_message`` (a
    record object, a BytesIO write per field); here a message is one struct pack
    and two appends to the chunk buffer. Everything else (header, schemas,
    chunks, indexes, summary, footer) is serialised by the ``mcap.records``
    classes, so the file layout is the library's. Schemas and channels are
    written as top-level records at the start (allowed by the MCAP spec, and
    repeated in the summary) so that a file cut short in its first chunk still
    names its topics.
    """

    def __init__(self, path: Path, chunk_size: int, profile: str, library: str) -> None:
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

        self._rb = RecordBuilder()
        self._out = _UnbufferedFile(path)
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
        self.index: dict[int, list[int]] = {}
        self._out.write(MCAP_MAGIC)
        self._emit(Header(profile=profile, library=library))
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
        """Append one message (the loop inlines this; kept for other callers)."""
        chunk = self.chunk
        self.index[channel_id] += (log_time, len(chunk))
        chunk += _MSG_HEAD.pack(0x05, 22 + len(data), channel_id, sequence, log_time, log_time)
        chunk += data
        if len(chunk) >= self.chunk_size:
            self.finish_chunk()

    def finish_chunk(self) -> None:
        """Compress and write the chunk being filled, then its message indexes."""
        from mcap.records import Chunk, ChunkIndex

        records = bytes(self.chunk)
        if not records:
            return
        t0 = t1 = None
        for entries in self.index.values():
            if entries:
                ts = entries[0::2]
                lo, hi = min(ts), max(ts)
                t0 = lo if t0 is None else min(t0, lo)
                t1 = hi if t1 is None else max(t1, hi)
        assert t0 is not None and t1 is not None
        compressed = _compress(records)
        start, length = self._emit(
            Chunk(
                compression=CHUNK_COMPRESSION,
                data=compressed,
                message_start_time=t0,
                message_end_time=t1,
                uncompressed_crc=zlib.crc32(records),
                uncompressed_size=len(records),
            )
        )
        offsets: dict[int, int] = {}
        parts = []
        pos = self._out.tell()
        for cid, entries in self.index.items():
            if not entries:
                continue
            body = np.asarray(entries, dtype="<u8").tobytes()
            offsets[cid] = pos
            part = _MSG_INDEX_HEAD.pack(0x07, 6 + len(body), cid, len(body)) + body
            parts.append(part)
            pos += len(part)
            self._counts[cid] += len(entries) // 2
            entries.clear()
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
                uncompressed_size=len(records),
            )
        )
        self._t0 = t0 if self._t0 is None else min(self._t0, t0)
        self._t1 = max(self._t1, t1)
        self.chunk_count += 1
        self.chunk.clear()  # in place: the writer holds a reference to it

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
    """Writes one run to an MCAP file; see the module docstring for the format."""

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
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        n = self.n = int(n_joints)
        self.with_ee = with_ee
        self.schema_text = tick_schema(n, with_ee)
        self.dtype = schema_dtype(self.schema_text)
        self._start_ns = int(start_time_ns)
        meta = {k: str(v) for k, v in metadata.items()}
        # What the reader needs to rebuild the tick layout if the process dies before
        # its first chunk reaches the file.
        meta.setdefault("n_joints", str(n))
        meta["with_ee"] = "true" if with_ee else "false"
        self.joint_state_names = joint_state_names(meta, n)
        meta["joint_state_names"] = json.dumps(self.joint_state_names)
        self._mcap = m = _ChunkedMcap(self.path, chunk_size, "ros2", LIBRARY)
        # Run metadata and config first: a file cut anywhere later still says what it was.
        m.metadata(META_RUN, meta)
        m.attachment(
            start_time_ns, start_time_ns, CONFIG_ATTACHMENT, "application/toml", config_text.encode()
        )
        sid = m.schema(TICK_SCHEMA, "ros2msg", self.schema_text.encode())
        self._cid = m.channel(TICK_TOPIC, "cdr", sid, {"n_joints": str(n)})
        js_sid = m.schema(JOINT_STATE_SCHEMA, "ros2msg", JOINT_STATE_MSGDEF.encode())
        self._js_cid = m.channel(JOINT_STATE_TOPIC, "cdr", js_sid, {})
        self._js = JointStateEncoder(self.joint_state_names)
        self.samples = 0
        self._closed = False
        # Both messages of a tick have a fixed size, so their record headers (which hold
        # the length) and every constant byte are packed by two Structs per tick:
        # [message header, CDR header, k, t] ... [timing, overrun, message header, CDR
        # header, stamp]; the joint block and the JointState's names sit in between.
        self._jbytes = 8 * n * len(JOINT_SIGNALS)
        tick_len = 4 + self.dtype.itemsize
        self._tick_record = 31 + tick_len  # 9 (opcode, length) + 22 (channel, seq, times) + payload
        self._pre = struct.Struct("<BQHIQQ4sQd")
        self._pre_const = (0x05, 22 + tick_len, self._cid)
        self._mid = struct.Struct("<dddBBQHIQQ4siI")
        self._mid_const = (0x05, 22 + self._js.size, self._js_cid)
        self._no_ee = np.full(3, math.nan).tobytes()
        # Where x, xdot and tau (rows 0, 1 and 8 of JOINT_SIGNALS) sit in the joint block.
        self._rows = ((0, 8 * n), (8 * n, 16 * n), (64 * n, 72 * n))
        self._idx_tick = m.index[self._cid]
        self._idx_js = m.index[self._js_cid]

    def _joint_bytes(self, joints: Sequence[Any]) -> bytes:
        """The joint block for arrays that are not n float64 each (slow, converting path)."""
        arr = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1) for a in joints])
        if arr.size != len(JOINT_SIGNALS) * self.n:
            raise ValueError(
                f"expected {len(JOINT_SIGNALS)} arrays of {self.n} values, got {arr.size} values"
            )
        return arr.tobytes()

    def _ee_bytes(self, ee: Any) -> bytes:
        if ee is None:
            return self._no_ee
        raw = ee.tobytes() if isinstance(ee, np.ndarray) and ee.dtype == np.float64 else b""
        return raw if len(raw) == 24 else np.asarray(ee, dtype=np.float64).reshape(3).tobytes()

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
        """Append one tick (both topics). ``joints`` are the JOINT_SIGNALS arrays, in order."""
        # Fast path: n float64 per array, so the bytes can be joined without a numpy copy.
        try:
            jb = b"".join([a.tobytes() for a in joints])
        except AttributeError:
            jb = b""
        if len(jb) != self._jbytes:
            jb = self._joint_bytes(joints)
        ts = self._start_ns + round(t * 1e9) if log_time_ns is None else int(log_time_ns)
        seq = k & 0xFFFFFFFF
        sec, nsec = divmod(ts, 1_000_000_000)
        op, tick_len, cid = self._pre_const
        op2, js_len, js_cid = self._mid_const
        if self.with_ee:
            eeb, eedb = self._ee_bytes(ee), self._ee_bytes(ee_d)
        else:
            eeb = eedb = b""
        (a0, a1), (b0, b1), (c0, c1) = self._rows
        js = self._js
        m = self._mcap
        chunk = m.chunk
        off = len(chunk)
        self._idx_tick += (ts, off)
        self._idx_js += (ts, off + self._tick_record)
        # Two MCAP message records: ControlTick, then JointState (position x, velocity
        # xdot, effort tau), appended to the chunk in one piece.
        chunk += b"".join(
            (
                self._pre.pack(op, tick_len, cid, seq, ts, ts, CDR_LE_HEADER, k, t),
                jb,
                eeb,
                eedb,
                self._mid.pack(
                    period_s,
                    compute_s,
                    feedback_age_s,
                    1 if overrun else 0,
                    op2,
                    js_len,
                    js_cid,
                    seq,
                    ts,
                    ts,
                    CDR_LE_HEADER,
                    sec,
                    nsec,
                ),
                js.prefix,
                jb[a0:a1],
                js.between,
                jb[b0:b1],
                js.between,
                jb[c0:c1],
            )
        )
        if len(chunk) >= m.chunk_size:
            m.finish_chunk()
        self.samples += 1

    def finish(self, status: str, reason: str = "", extra: dict[str, Any] | None = None) -> None:
        """Write how the run ended and close the file (idempotent)."""
        if self._closed:
            return
        if status not in END_STATUSES:
            raise ValueError(f"unknown end status {status!r}")
        end = {"status": status, "reason": reason, "samples": str(self.samples)}
        for key, value in (extra or {}).items():
            end[key] = value if isinstance(value, str) else json.dumps(value)
        try:
            # The tick data first: if closing fails half-way, the samples are on disk.
            self._mcap.finish_chunk()
            self._mcap.metadata(META_END, end)
        finally:
            self._closed = True
            self._mcap.close()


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
    #: Bytes of the file that were read as complete records (== file_size when whole).
    valid_bytes: int = 0
    chunks: int = 0
    #: Why reading stopped early, for a truncated file ("" otherwise).
    truncation: str = ""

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


# --- reading ------------------------------------------------------------------------------------

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x03, 0x04, 0x05, 0x06
_OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x09, 0x0C, 0x0F


class _Corrupt(Exception):
    """A complete record that does not decode."""


class _Body:
    """Little-endian field reader over one record body (bounds-checked)."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes | memoryview, pos: int, end: int) -> None:
        self.buf, self.pos, self.end = buf, pos, end

    def _take(self, n: int) -> int:
        p = self.pos
        if p + n > self.end:
            raise _Corrupt("record field runs past the end of its record")
        self.pos = p + n
        return p

    def u16(self) -> int:
        return _U16.unpack_from(self.buf, self._take(2))[0]

    def u32(self) -> int:
        return _U32.unpack_from(self.buf, self._take(4))[0]

    def u64(self) -> int:
        return _U64.unpack_from(self.buf, self._take(8))[0]

    def raw(self, n: int) -> bytes:
        p = self._take(n)
        return bytes(self.buf[p : p + n])

    def string(self) -> str:
        try:
            return self.raw(self.u32()).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _Corrupt(f"invalid UTF-8 in a string field ({exc.reason})") from None

    def string_map(self) -> dict[str, str]:
        size = self.u32()
        stop = self.pos + size
        if stop > self.end:
            raise _Corrupt("map field runs past the end of its record")
        out: dict[str, str] = {}
        while self.pos < stop:
            key = self.string()
            out[key] = self.string()
        return out


class _LogScan:
    """One pass over an MCAP file's data section: our records, message payloads, counts."""

    def __init__(self) -> None:
        self.profile = self.library = ""
        self.meta: dict[str, str] = {}
        self.end: dict[str, str] | None = None
        self.config_text: str | None = None
        self.schemas: dict[int, tuple[str, str, bytes]] = {}  # id -> (name, encoding, data)
        self.channels: dict[int, tuple[str, int]] = {}  # id -> (topic, schema id)
        self.counts: dict[int, int] = {}
        self.tick_cid: int | None = None
        self.ticks: list[bytes] = []
        self.chunks = 0
        self.messages = 0

    def top_record(self, op: int, buf: memoryview, start: int, end: int) -> bool:
        """Handle one top-level record; False at the end of the data section."""
        if op == _OP_CHUNK:
            self.chunk(buf, start, end)
        elif op in (_OP_MESSAGE, _OP_SCHEMA, _OP_CHANNEL):
            self.inner_record(op, buf, start, end)
        elif op == _OP_HEADER:
            b = _Body(buf, start, end)
            self.profile, self.library = b.string(), b.string()
        elif op == _OP_METADATA:
            b = _Body(buf, start, end)
            name = b.string()
            values = b.string_map()
            if name == META_RUN:
                self.meta = values
            elif name == META_END:
                self.end = values
        elif op == _OP_ATTACHMENT:
            b = _Body(buf, start, end)
            b.u64(), b.u64()
            name, _media = b.string(), b.string()
            size = b.u64()
            if name == CONFIG_ATTACHMENT:
                self.config_text = b.raw(size).decode("utf-8", "replace")
        elif op == _OP_DATA_END:
            return False
        # Index, statistics and unknown records carry nothing the reader needs.
        return True

    def chunk(self, buf: memoryview, start: int, end: int) -> None:
        b = _Body(buf, start, end)
        b.u64(), b.u64()
        size, crc = b.u64(), b.u32()
        compression = b.string()
        n = b.u64()
        p = b._take(n)
        data = buf[p : p + n]
        try:
            if compression == "zstd":
                import zstandard

                records = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
            elif compression == "lz4":
                records = lz4.frame.decompress(data)
            elif compression == "":
                records = bytes(data)
            else:
                raise _Corrupt(f"chunk with unknown compression {compression!r}")
        except _Corrupt:
            raise
        except Exception as exc:  # zstd/lz4 raise their own error types
            raise _Corrupt(f"chunk does not decompress ({exc})") from None
        if len(records) != size or (crc and zlib.crc32(records) != crc):
            raise _Corrupt("chunk fails its CRC check")
        view = memoryview(records)
        off, stop = 0, len(records)
        while off < stop:
            if off + 9 > stop:
                raise _Corrupt("chunk ends inside a record header")
            op = records[off]
            length = _U64.unpack_from(records, off + 1)[0]
            body = off + 9
            off = body + length
            if off > stop:
                raise _Corrupt("record runs past the end of its chunk")
            self.inner_record(op, view, body, off)
        self.chunks += 1

    def inner_record(self, op: int, buf: memoryview, start: int, end: int) -> None:
        if op == _OP_MESSAGE:
            if end - start < 22:
                raise _Corrupt("message record too short")
            cid = _U16.unpack_from(buf, start)[0]
            self.counts[cid] = self.counts.get(cid, 0) + 1
            self.messages += 1
            if cid == self.tick_cid:
                self.ticks.append(bytes(buf[start + 22 : end]))
            elif self.tick_cid is None and not self.meta and self.messages == 1:
                # Our writer puts its metadata and tick channel before any message;
                # no need to read all of someone else's file to know it is not ours.
                raise LogError("not-ours")
        elif op == _OP_SCHEMA:
            b = _Body(buf, start, end)
            sid = b.u16()
            name, encoding = b.string(), b.string()
            self.schemas[sid] = (name, encoding, b.raw(b.u32()))
        elif op == _OP_CHANNEL:
            b = _Body(buf, start, end)
            cid, sid = b.u16(), b.u16()
            topic = b.string()
            self.channels[cid] = (topic, sid)
            if topic == TICK_TOPIC:
                self.tick_cid = cid


def _scan(buf: memoryview, scan: _LogScan) -> tuple[int, str]:
    """Walk the top-level records. Returns (bytes validly read, truncation note or "")."""
    size = len(buf)
    off = len(MCAP_MAGIC)
    while True:
        if off == size:
            return off, f"file ends after its last complete record at byte {off}, with no end-of-data record"
        if off + 9 > size:
            return off, f"file ends inside a record header at byte {off}"
        op = buf[off]
        if op == 0:
            # A zero-filled tail (a file system's unwritten blocks after a crash).
            return off, f"zero bytes instead of a record from byte {off}"
        length = _U64.unpack_from(buf, off + 1)[0]
        body = off + 9
        end = body + length
        if end > size:
            return off, f"file ends inside a record at byte {off} (record of {length} bytes)"
        try:
            more = scan.top_record(op, buf, body, end)
        except _Corrupt as exc:
            raise _Corrupt(f"at byte {off}: {exc}") from None
        off = end
        if not more:
            return off, ""


def read_log(path: str | Path) -> RunLog:
    """Load a run log; a file cut short is read up to its last complete chunk.

    Raises :class:`LogError` (one line) for a missing or unreadable file, a
    non-MCAP file, a corrupt MCAP file (a complete record that does not decode,
    e.g. a chunk failing its CRC), or an MCAP file that is not an ffotsmc log.
    A file that merely stops early (a killed run) is not an error: the result
    has ``truncated=True`` and the samples of every complete chunk.
    """
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: log file not found")
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    try:
        fh = open(p, "rb")  # noqa: SIM115 - closed below, after the mmap
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror or exc}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size < len(MCAP_MAGIC) or fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogError(f"{p}: not an MCAP file" + (" (empty)" if size == 0 else ""))
        # mmap: a long hardware log is paged in as it is read, not copied whole.
        scan = _LogScan()
        error = ""
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            view = memoryview(mm)
            # Errors become strings here: a live exception's traceback would keep
            # slices of the mapping alive, and the mapping cannot close under them.
            try:
                valid, truncation = _scan(view, scan)
            except _Corrupt as exc:
                error = f"{p}: corrupt MCAP file ({exc})"
            except LogError:
                error = _not_ours(p, scan)
            view.release()
        if error:
            raise LogError(error)
    if not scan.meta:
        if scan.tick_cid is None and not scan.channels and truncation:
            raise LogError(f"{p}: MCAP file cut short before any ffotsmc data ({truncation})")
        raise LogError(_not_ours(p, scan))
    n_meta = int(scan.meta.get("n_joints", "0") or 0)
    if scan.tick_cid is not None:
        topic, sid = scan.channels[scan.tick_cid]
        if sid not in scan.schemas or scan.schemas[sid][0] != TICK_SCHEMA:
            raise LogError(f"{p}: {TICK_TOPIC} does not carry {TICK_SCHEMA} messages")
        schema_text = scan.schemas[sid][2].decode("utf-8", "replace")
    elif truncation and n_meta > 0:
        # Killed before the first chunk: the metadata says what the messages would have been.
        schema_text = tick_schema(n_meta, scan.meta.get("with_ee") == "true")
    else:
        raise LogError(_not_ours(p, scan))
    dtype = schema_dtype(schema_text)
    size_msg = 4 + dtype.itemsize
    good = [d[4:] for d in scan.ticks if len(d) == size_msg and d[:4] == CDR_LE_HEADER]
    if len(good) != len(scan.ticks):
        raise LogError(
            f"{p}: corrupt MCAP file ({len(scan.ticks) - len(good)} {TICK_TOPIC} messages "
            f"do not match their schema)"
        )
    arr = np.frombuffer(b"".join(good), dtype=dtype)
    data = {name: arr[name] for name in dtype.names}
    topic_counts = {t: scan.counts.get(c, 0) for c, (t, _) in scan.channels.items()}
    topic_schemas = {t: scan.schemas.get(s, ("?", "", b""))[0] for t, s in scan.channels.values()}
    return RunLog(
        path=p,
        meta=scan.meta,
        end=scan.end,
        config_text=scan.config_text,
        truncated=bool(truncation),
        data=data,
        schema_text=schema_text,
        topic_counts=topic_counts,
        topic_schemas=topic_schemas,
        profile=scan.profile,
        library=scan.library,
        file_size=size,
        valid_bytes=valid,
        chunks=scan.chunks,
        truncation=truncation,
    )


def _not_ours(p: Path, scan: _LogScan) -> str:
    topics = sorted({t for t, _ in scan.channels.values()})
    who = f"written by {scan.library!r}" if scan.library else "from another program"
    shown = ", ".join(topics[:4]) + (", ..." if len(topics) > 4 else "")
    return (
        f"{p}: an MCAP file {who}, not an ffotsmc run log (no {TICK_TOPIC} topic"
        + (f"; topics: {shown}" if topics else "")
        + ")"
    )
