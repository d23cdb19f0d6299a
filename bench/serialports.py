"""The serial ports pyserial finds, each with the name that survives a replug where there is one.

A USB serial adapter's ``/dev/ttyUSB0`` is handed out in plug order: pulled and put back while
another adapter holds it (or before the kernel has let go of it), it comes back as
``/dev/ttyUSB1``, and a bench that reconnects to the path it was given never finds its OBC
again. On Linux, udev also names each adapter by its vendor, model and serial number under
``/dev/serial/by-id/``; that link follows the adapter to whatever ``ttyUSB`` it gets, so it is
the path to connect to.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

BY_ID_DIR = Path("/dev/serial/by-id")


@dataclass(frozen=True)
class SerialPort:
    device: str  # the kernel's name now, e.g. /dev/ttyUSB0
    description: str
    hwid: str
    stable_path: str | None  # its /dev/serial/by-id link, when udev made one

    @property
    def path(self) -> str:
        """What to connect to (``--port``): the by-id link if there is one, else the device."""
        return self.stable_path or self.device


def stable_paths(by_id_dir: Path | None = None) -> dict[str, str]:
    """Device (resolved) -> its by-id link, for every link in ``by_id_dir`` (default
    ``BY_ID_DIR``; none there: {})."""
    out: dict[str, str] = {}
    try:
        links = sorted((by_id_dir or BY_ID_DIR).iterdir())
    except OSError:  # no such folder: not Linux, no udev, or no USB serial adapter
        return out
    for link in links:
        out.setdefault(os.path.realpath(link), str(link))
    return out


def serial_ports(by_id_dir: Path | None = None) -> list[SerialPort]:
    """pyserial's ports, sorted by device, each with its by-id link if it has one."""
    from serial.tools import list_ports

    stable = stable_paths(by_id_dir)
    return [
        SerialPort(
            port.device,
            port.description,
            port.hwid,
            stable.get(os.path.realpath(port.device)),
        )
        for port in sorted(list_ports.comports(), key=lambda port: port.device)
    ]
