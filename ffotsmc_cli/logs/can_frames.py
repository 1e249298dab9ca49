"""The raw CAN traffic of a run: topic ``/can/frames``, one ``can_msgs/msg/Frame`` per frame.

Every frame the arm received (feedback, other nodes' traffic, error frames) and
every frame it sent (commands, the stop's hold and enable = 0) goes to the log,
so a bus problem can be looked at frame by frame after the run, in Foxglove, or
as a Vector ``.asc`` / ``.blf`` file (``ffotsmc info LOG --export-can FILE``,
:func:`export_can`, written by python-can's own ``ASCWriter`` / ``BLFWriter``).

The message is ROS 2's ``can_msgs/msg/Frame`` (the schema below, CDR little
endian): ``header.stamp`` is the interface's receive timestamp of a received frame
and the host's send time of a sent one; ``header.frame_id`` is ``"rx"`` or ``"tx"``
(the direction, which the ROS message has no field for); ``data`` holds the first
8 bytes (classic CAN; ``dlc`` is the frame's real length).

Capture does not block the control loop: the arm only appends each
``can.Message`` to a list (a deque where a receive thread appends, the CiA 402
arm's) on its receive and send paths (:class:`FrameLog` takes
the list from ``CanArm.frames``); the loop drains it into the log after each
tick's own record, in the slack after the commands went out. Its cost is in
``benchmarks/bench_log.py``'s CAN case and docs/can.md. The encoder is
hand-written (one ``struct`` pack of a fixed layout) for that cost; the
round trip through ``mcap_ros2``'s decoder is ``tests/test_can_frames.py``.
"""

from __future__ import annotations

import struct
from collections import deque
from pathlib import Path
from typing import Any

from ffotsmc_cli.logs.schema import CDR_LE_HEADER, HEADER_MSGDEFS, MSGDEF_SEP

#: Topic and schema of the frames.
FRAMES_TOPIC = "/can/frames"
FRAME_SCHEMA = "can_msgs/msg/Frame"
FRAME_MSGDEF = (
    "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\n"
    "uint8 dlc\nuint8[8] data\n" + MSGDEF_SEP + HEADER_MSGDEFS
)

# CDR (little endian): encapsulation header, stamp (sec, nanosec), frame_id as
# length 3 + "rx\0"/"tx\0", one pad byte to align the uint32 id, the three bools,
# dlc, data[8]. Alignment counts from after the 4-byte encapsulation header.
_FRAME = struct.Struct("<4siII3sxIBBBB8s")
_RX, _TX = b"rx\x00", b"tx\x00"
#: Formats ``info --export-can`` writes, by suffix (python-can's writers).
EXPORT_SUFFIXES = (".asc", ".blf")


def encode_frame(msg: Any) -> tuple[int, bytes]:
    """(log time ns, CDR bytes) of one ``can.Message``."""
    ts = int(msg.timestamp * 1e9)
    sec, nsec = divmod(ts, 1_000_000_000)
    data = bytes(msg.data[:8]).ljust(8, b"\x00")
    return ts, _FRAME.pack(
        CDR_LE_HEADER,
        sec,
        nsec,
        3,
        _RX if msg.is_rx else _TX,
        msg.arbitration_id,
        1 if msg.is_remote_frame else 0,
        1 if msg.is_extended_id else 0,
        1 if msg.is_error_frame else 0,
        msg.dlc,
        data,
    )


def decode_frame(raw: bytes) -> dict[str, Any]:
    """The fields of one encoded frame (for :func:`export_can`)."""
    _, sec, nsec, _, direction, can_id, rtr, ext, err, dlc, data = _FRAME.unpack_from(raw)
    return {
        "timestamp": sec + nsec * 1e-9,
        "arbitration_id": can_id,
        "is_remote_frame": bool(rtr),
        "is_extended_id": bool(ext),
        "is_error_frame": bool(err),
        "dlc": dlc,
        "data": data[: min(dlc, 8)],
        "is_rx": direction == _RX,
    }


class FrameLog:
    """Drains a plant's captured frames into the run's log (module docstring)."""

    def __init__(self, writer: Any, frames: list[Any] | deque[Any]) -> None:
        self._add = writer.add_topic(FRAMES_TOPIC, FRAME_SCHEMA, FRAME_MSGDEF)
        self._frames = frames
        self._seq = 0
        self.written = 0

    @classmethod
    def attach(cls, writer: Any, plant: Any) -> FrameLog | None:
        """A FrameLog for a plant that captures frames (``plant.frames`` a list), else None."""
        frames = getattr(plant, "frames", None)
        return cls(writer, frames) if isinstance(frames, (list, deque)) else None

    def drain(self) -> None:
        """Write every frame captured since the last call; the list is emptied.

        :func:`encode_frame`, inlined: this runs every tick (about 2 us a frame)."""
        frames = self._frames
        if not frames:
            return
        # A deque is appended to by another thread meanwhile (a receive thread): take
        # what is there now, leave the rest for the next call.
        batch = [frames.popleft() for _ in range(len(frames))] if isinstance(frames, deque) else frames
        add, seq, pack = self._add, self._seq, _FRAME.pack
        rx, tx, cdr = _RX, _TX, CDR_LE_HEADER
        for msg in batch:
            ts = int(msg.timestamp * 1e9)
            data = msg.data
            if len(data) != 8:
                data = bytes(data[:8]).ljust(8, b"\x00")
            add(
                ts,
                seq & 0xFFFFFFFF,
                pack(
                    cdr,
                    ts // 1_000_000_000,
                    ts % 1_000_000_000,
                    3,
                    rx if msg.is_rx else tx,
                    msg.arbitration_id,
                    msg.is_remote_frame,
                    msg.is_extended_id,
                    msg.is_error_frame,
                    msg.dlc,
                    data,
                ),
            )
            seq += 1
        self.written += seq - self._seq
        self._seq = seq
        if batch is frames:
            frames.clear()


def export_can(log_path: str | Path, out: str | Path) -> int:
    """Write the log's ``/can/frames`` to ``out`` (``.asc`` or ``.blf``) with python-can's
    writers; returns the number of frames. ValueError (one line) for what cannot be done;
    ``out`` is never replaced."""
    import can
    from mcap.reader import make_reader

    out = Path(out)
    if out.suffix.lower() not in EXPORT_SUFFIXES:
        raise ValueError(f"--export-can: {out}: expected a .asc or .blf file name")
    if out.exists() or out.is_symlink():
        raise ValueError(f"--export-can: {out} exists; it is never replaced")
    frames = []
    try:
        with open(log_path, "rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages(topics=[FRAMES_TOPIC]):
                frames.append(decode_frame(message.data))
    except (OSError, struct.error) as exc:
        raise ValueError(f"--export-can: cannot read the frames of {log_path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - mcap raises many kinds for a damaged file
        why = type(exc).__name__
        raise ValueError(f"--export-can: {log_path}: the frames are unreadable ({why})") from None
    if not frames:
        raise ValueError(
            f"--export-can: {log_path} has no {FRAMES_TOPIC} (not a CAN run, or recorded without)"
        )
    frames.sort(key=lambda fr: fr["timestamp"])
    writer_cls = can.ASCWriter if out.suffix.lower() == ".asc" else can.BLFWriter
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(out, "xb"):
            pass  # exclusive create: a file that appeared meanwhile is not replaced
        writer = writer_cls(out)
    except OSError as exc:
        raise ValueError(f"--export-can: cannot write {out}: {exc}") from None
    try:
        for fr in frames:
            writer.on_message_received(can.Message(channel=0, **fr))
    finally:
        writer.stop()
    return len(frames)
