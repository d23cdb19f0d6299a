# mypy: disable-error-code="attr-defined"
# (the stubs of pyserial declare none of the client's private state this subclass works with)
"""pyserial's RFC 2217 client, with what it receives queued in runs of bytes rather than byte by
byte.

pyserial 3.5's ``rfc2217.Serial`` puts every byte it receives into a ``queue.Queue`` (and
``read`` takes them one ``get`` at a time): at 500 Hz telemetry about 15,000 queue operations
a second in the link engine, each a lock and a hand-over of the GIL between its reader thread
and the link's, so that on a loaded machine the telemetry reached the bench late and the
setpoints it answers with were late at the OBC. Here the Telnet stream is cut at its IAC bytes
(0xFF): the plain runs between them are queued whole, and only the commands around them are
read byte by byte, with pyserial's own handlers (negotiation, sub-negotiation). ``read``,
``in_waiting`` and ``reset_input_buffer`` count bytes over the queued runs.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

from serial import rfc2217
from serial.serialutil import PortNotOpenError, SerialException, Timeout

_IAC, _SB, _SE = rfc2217.IAC, rfc2217.SB, rfc2217.SE
_NEGOTIATIONS = (rfc2217.DO, rfc2217.DONT, rfc2217.WILL, rfc2217.WONT)
_NORMAL, _IAC_SEEN, _NEGOTIATE = rfc2217.M_NORMAL, rfc2217.M_IAC_SEEN, rfc2217.M_NEGOTIATE


class Serial(rfc2217.Serial):
    """``rfc2217://HOST:PORT`` as pyserial opens it, its received bytes queued in runs."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._leftover = bytearray()  # of the run ``read`` took last
        self._queued_bytes = 0  # in the runs still queued
        self._count_lock = threading.Lock()
        super().__init__(*args, **kwargs)

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return len(self._leftover) + self._queued_bytes

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        out = bytearray(self._leftover[:size])
        del self._leftover[:size]
        timeout = Timeout(self._timeout)
        while len(out) < size:
            if self._thread is None or not self._thread.is_alive():
                raise SerialException("connection failed (reader thread died)")
            try:  # what is queued already, whatever the timeout; then wait up to it
                run = self._read_buffer.get_nowait()
            except queue.Empty:
                if timeout.expired():
                    break
                try:
                    run = self._read_buffer.get(True, timeout.time_left())
                except queue.Empty:
                    break
            if run is None:  # the connection ended
                break
            with self._count_lock:
                self._queued_bytes -= len(run)
            need = size - len(out)
            out += run[:need]
            self._leftover += run[need:]
        return bytes(out)

    def reset_input_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        self.rfc2217_send_purge(rfc2217.PURGE_RECEIVE_BUFFER)
        with self._count_lock:  # emptied and counted together: no run queued in between
            while not self._read_buffer.empty():
                self._read_buffer.get_nowait()
            self._queued_bytes = 0
        self._leftover.clear()

    def _queue(self, run: bytearray) -> None:
        if run:
            with self._count_lock:  # counted and queued together (the queue never blocks)
                self._queued_bytes += len(run)
                self._read_buffer.put(bytes(run))
            run.clear()

    def _telnet_read_loop(self) -> None:
        """pyserial's read loop (the same states and handlers), with the bytes between IACs
        taken as whole runs."""
        mode = _NORMAL
        suboption: bytearray | None = None
        command = b""
        while self.is_open:
            try:
                data = self._socket.recv(1024)
            except TimeoutError:  # socket.timeout
                continue  # to look at is_open from time to time
            except OSError:
                self._read_buffer.put(None)
                break
            if not data:
                self._read_buffer.put(None)
                break  # the connection was closed
            plain = bytearray()
            i, n = 0, len(data)
            while i < n:
                if mode == _NORMAL:
                    j = data.find(_IAC, i)
                    end = n if j < 0 else j
                    if suboption is not None:
                        suboption += data[i:end]
                    else:
                        plain += data[i:end]
                    if j < 0:
                        break
                    mode, i = _IAC_SEEN, j + 1
                    continue
                byte = data[i : i + 1]
                i += 1
                if mode == _IAC_SEEN:
                    mode = _NORMAL
                    if byte == _IAC:  # a doubled IAC is a data byte 0xFF
                        if suboption is not None:
                            suboption += _IAC
                        else:
                            plain += _IAC
                    elif byte == _SB:
                        suboption = bytearray()
                    elif byte == _SE:
                        self._queue(plain)
                        self._telnet_process_subnegotiation(bytes(suboption or b""))
                        suboption = None
                    elif byte in _NEGOTIATIONS:
                        command, mode = byte, _NEGOTIATE
                    else:
                        self._telnet_process_command(byte)
                else:  # _NEGOTIATE: the option after DO, DONT, WILL or WONT
                    self._telnet_negotiate_option(command, byte)
                    mode = _NORMAL
            self._queue(plain)


__all__ = ["Serial"]
