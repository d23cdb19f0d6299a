"""``python -m bench.engine --fd N``: the link engine process, started by
``bench.engine.client.EngineClient`` with its end of a socket pair as descriptor N. The first
message on it is the ``EngineOptions``; the process ends when the client closes the session or
its end of the socket closes."""

from __future__ import annotations

import argparse
import signal
import socket
import sys
from multiprocessing.connection import Connection

from bench.engine.ipc import Channel
from bench.engine.server import Engine, EngineOptions


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.engine")
    parser.add_argument("--fd", type=int, required=True, help="the client's socket descriptor")
    args = parser.parse_args(argv)
    # the client decides when the session ends: a Ctrl-C at its terminal reaches the client
    # (this process has a session of its own), a SIGTERM here is a Stop like the client leaving
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sock = socket.socket(fileno=args.fd)
    channel = Channel(Connection(sock.detach()))
    signal.signal(signal.SIGTERM, lambda *_: channel.close())
    try:
        options = channel.recv()
    except (EOFError, OSError):
        return 1
    if not isinstance(options, EngineOptions):
        print(
            f"bench engine: expected EngineOptions, got {type(options).__name__}", file=sys.stderr
        )
        return 2
    return Engine(channel, options).run()


if __name__ == "__main__":
    sys.exit(main())
