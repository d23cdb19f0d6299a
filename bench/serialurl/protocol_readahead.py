"""``readahead://DEVICE``: a POSIX serial port that reads what the OS holds at once and serves
small reads from it.

python-can 4.6's slcan interface reads its adapter one byte per ``read(1)`` (two system calls
each: pyserial selects, then reads), about 50 calls per 8-byte frame; at the three frames of
each 500 Hz telemetry message that is 70 000 calls a second, each of which hands the GIL over,
so the link's reader falls behind whenever another thread of the engine computes (python-can
issue 2027, fixed upstream after 4.6.1 by reading everything available). Behind this handler
``read(1)`` takes a byte from a buffer filled by one ``os.read`` of what the OS holds, and
``in_waiting`` counts that buffer too, so the slcan parser stays python-can's own.
"""

from __future__ import annotations

from typing import Any

from serial.serialposix import Serial as PosixSerial

SCHEME = "readahead://"


class Serial(PosixSerial):
    """pyserial's POSIX port with a read-ahead buffer."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._readahead = bytearray()
        super().__init__(*args, **kwargs)

    @property
    def in_waiting(self) -> int:
        return len(self._readahead) + super().in_waiting

    def read(self, size: int = 1) -> bytes:
        if not self._readahead:
            waiting = super().in_waiting
            if not waiting:  # nothing there: wait as the port's timeout says
                return super().read(size)
            self._readahead += super().read(waiting)
        out = bytes(self._readahead[:size])
        del self._readahead[:size]
        return out

    def reset_input_buffer(self) -> None:
        self._readahead.clear()
        super().reset_input_buffer()


def serial_class_for_url(url: str) -> tuple[str, type[Serial]]:
    """pyserial's hook: the device path and the class that opens it."""
    return url[len(SCHEME) :] if url.lower().startswith(SCHEME) else url, Serial
