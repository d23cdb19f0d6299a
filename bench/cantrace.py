"""A session's CAN frames as a CAN trace: ``bench export SESSION --format asc|blf``.

The frames recorded on ``/link/can`` (a session of ``bench --can``) go through python-can's own
writers, :class:`can.ASCWriter` (Vector ASCII, CANalyzer/CANoe's ``.asc``) and
:class:`can.BLFWriter` (Vector binary logging format, ``.blf``), each with its host timestamp,
direction (Rx: received from the OBC, Tx: sent by the bench) and kind (error, remote, extended
and FD frames as recorded). Decode the trace with ``protocol/afc.dbc`` (the single-frame
messages) or reassemble it with ``protocol.can.CanReassembler``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can

from bench.export import ExportError
from bench.sessionfile.format import (
    CAN_FLAG_ERROR,
    CAN_FLAG_EXTENDED,
    CAN_FLAG_FD,
    CAN_FLAG_REMOTE,
    CAN_FLAG_RX,
)
from bench.sessionfile.model import CanFrames
from bench.sessionfile.reader import Session

TRACE_WRITERS = {"asc": can.ASCWriter, "blf": can.BLFWriter}
TRACE_CHANNEL = 0  # one bus: channel 1 in the trace (python-can counts from 0)


def trace_messages(frames: CanFrames) -> Iterator[can.Message]:
    """The recorded frames as python-can messages, timestamped with their host times (s)."""
    for i in range(len(frames)):
        flags = int(frames.flags[i])
        data = frames.frame_data(i)
        yield can.Message(
            timestamp=int(frames.host_time_ns[i]) / 1e9,
            arbitration_id=int(frames.arbitration_id[i]),
            is_extended_id=bool(flags & CAN_FLAG_EXTENDED),
            is_remote_frame=bool(flags & CAN_FLAG_REMOTE),
            is_error_frame=bool(flags & CAN_FLAG_ERROR),
            is_fd=bool(flags & CAN_FLAG_FD),
            is_rx=bool(flags & CAN_FLAG_RX),
            dlc=len(data),
            data=data,
            channel=TRACE_CHANNEL,
        )


def export_can_trace(session: Session, fmt: str, out: Path) -> Path:
    """Write ``session``'s CAN frames to ``out`` as ``fmt`` (``"asc"`` or ``"blf"``)."""
    if fmt not in TRACE_WRITERS:
        raise ExportError(f"unknown CAN trace format {fmt!r}: use 'asc' or 'blf'")
    if out.suffix.lower() != f".{fmt}":
        raise ExportError(f"{fmt.upper()} export needs a .{fmt} file path, not {out}", out)
    if out.is_dir():
        raise ExportError(
            f"{out} is a directory: {fmt.upper()} export needs a .{fmt} file path", out
        )
    frames = session.can_frames
    if not len(frames):
        raise ExportError(
            f"{session.path} has no CAN frames: it was recorded over a serial link (--port or "
            "the embedded emulator); a CAN trace comes from a session recorded with --can"
        )
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        writer = TRACE_WRITERS[fmt](out)
    except OSError as error:
        raise ExportError(f"cannot write {out}: {error.strerror or error}", out) from error
    try:
        for message in trace_messages(frames):
            writer.on_message_received(message)
    finally:
        writer.stop()
    return out
