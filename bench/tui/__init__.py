"""The terminal UI of the bench (the only package that imports textual)."""

from __future__ import annotations

from bench.runner import SessionOptions


def run_tui(options: SessionOptions, *, connect: bool | None = None) -> int:
    """Run the UI until quit; returns an exit code (0, 2 usage/input error, 3 link error).

    With a port in ``options`` the session opens at once (a failure lands on the connect
    screen with the reason); without one the connect screen opens with the embedded emulated
    OBC preselected (Enter connects). The session is closed whatever happens."""
    from bench.tui.app import BenchApp

    app = BenchApp(options, connect=options.port is None if connect is None else connect)
    try:
        result = app.run()
    finally:
        app.close_session()  # after a crash too: disarm, complete the recording
    code = app.return_code
    return code if code is not None else (result or 0)
