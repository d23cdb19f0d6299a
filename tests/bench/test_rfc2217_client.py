"""The RFC 2217 client's read loop: the bytes between IACs queued in whole runs, a doubled IAC
a data byte 0xFF (also when the pair is cut between two receives), and ``read`` /
``in_waiting`` counting bytes, not queued runs. End to end it is
``tests/bench/test_transports_e2e.py`` (``rfc2217://`` against sim-obc)."""

from __future__ import annotations

import queue
import threading

from bench.serialurl.rfc2217 import Serial

IAC = b"\xff"


class Received:
    """A socket that gives these chunks, then the end of the connection."""

    def __init__(self, *chunks: bytes) -> None:
        self.chunks = list(chunks)

    def recv(self, _size: int) -> bytes:
        return self.chunks.pop(0) if self.chunks else b""


def client_reading(*chunks: bytes) -> Serial:
    port = Serial.__new__(Serial)  # not connected: only the read side's state
    port._leftover = bytearray()
    port._queued_bytes = 0
    port._count_lock = threading.Lock()
    port._read_buffer = queue.Queue()
    port._socket = Received(*chunks)
    port.is_open = True
    port._timeout = 0
    port._telnet_read_loop()  # returns at the end of the connection
    port._thread = threading.current_thread()  # alive: read() may look
    return port


def test_plain_runs_are_queued_whole_and_a_doubled_iac_is_one_data_byte():
    frame = bytes(range(0xF0, 0x100)) * 3  # 0xff in it three times, doubled on the wire
    wire = frame.replace(IAC, IAC + IAC)
    port = client_reading(wire[:20], wire[20:21], wire[21:])  # a doubled IAC cut in two
    runs = list(port._read_buffer.queue)
    assert len(runs) <= 4 and runs[-1] is None  # three receives, then the end
    assert port.in_waiting == len(frame)
    assert port.read(10) + port.read(5) + port.read(len(frame)) == frame
    assert port.in_waiting == 0
