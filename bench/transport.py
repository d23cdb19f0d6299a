"""Transports the link runs on beside pyserial's ports: a raw TCP socket (``socket://``).

pyserial's own ``socket://`` handler reports ``in_waiting`` as 0 or 1 (it only asks select()
whether something is there), so a reader that sizes its reads by ``in_waiting`` takes one byte
at a time and falls behind a 500 Hz stream. This one asks the socket how many bytes it holds
(FIONREAD), as a serial port would, and reads them at once. It has the methods the link uses
(``bench.link.Transport``), raises ``serial.SerialException`` when the peer has gone, and
never blocks longer than its read timeout.
"""

from __future__ import annotations

import array
import fcntl
import select
import socket
import termios
import urllib.parse

import serial

CONNECT_TIMEOUT_S = 2.0


def parse_socket_url(url: str) -> tuple[str, int]:
    """``socket://HOST:PORT`` -> (host, port); ValueError naming what is wrong."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "socket":
        raise ValueError(f"{url!r} is not a socket:// URL")
    if parts.query or parts.path not in ("", "/"):
        raise ValueError(f"{url!r}: socket:// takes HOST:PORT only (no options, no path)")
    if not parts.hostname or parts.port is None:
        raise ValueError(f"{url!r}: expected socket://HOST:PORT")
    return parts.hostname, parts.port


class TcpPort:
    """A connected TCP socket with the serial-port methods the link calls."""

    def __init__(self, url: str, *, timeout_s: float = 0.02) -> None:
        host, port = parse_socket_url(url)
        self.url = url
        self.timeout_s = timeout_s
        try:
            self._socket = socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S)
        except OSError as error:
            raise serial.SerialException(f"cannot connect to {host}:{port}: {error}") from error
        self._socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # frames go at once
        self._socket.settimeout(None)
        self._closed = False

    def fileno(self) -> int:
        return self._socket.fileno()

    @property
    def in_waiting(self) -> int:
        """Bytes the socket holds now (FIONREAD)."""
        if self._closed:
            raise serial.SerialException(f"{self.url} is closed")
        count = array.array("i", [0])
        try:
            fcntl.ioctl(self._socket.fileno(), termios.FIONREAD, count, True)
        except OSError as error:
            raise serial.SerialException(f"{self.url}: {error}") from error
        return int(count[0])

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes: what is there, or what arrives within the timeout (b"" if
        nothing); SerialException when the peer has closed the connection."""
        if self._closed:
            raise serial.SerialException(f"{self.url} is closed")
        try:
            ready, _, _ = select.select([self._socket], [], [], self.timeout_s)
            if not ready:
                return b""
            data = self._socket.recv(size)
        except OSError as error:
            raise serial.SerialException(f"{self.url}: {error}") from error
        if not data:
            raise serial.SerialException(f"{self.url}: the peer closed the connection")
        return data

    def write(self, data: bytes, /) -> int:
        if self._closed:
            raise serial.SerialException(f"{self.url} is closed")
        try:
            self._socket.sendall(data)
        except OSError as error:
            raise serial.SerialException(f"{self.url}: {error}") from error
        return len(data)

    def reset_input_buffer(self) -> None:
        """Drop what the socket holds now (as a serial port's flush when it is opened)."""
        while self.in_waiting:
            self._socket.recv(self.in_waiting)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._socket.close()
        except OSError:
            pass
