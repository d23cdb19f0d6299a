"""The terminal UI of the bench (the only package that imports textual)."""

from __future__ import annotations

from bench.runner import SessionOptions


def run_tui(options: SessionOptions) -> int:
    """Open a session with ``options``, run the UI on it until quit; returns an exit code
    (0, 2 usage/input error, 3 link error). The session is closed whatever happens."""
    from bench.tui.app import BenchApp

    app = BenchApp(options)
    try:
        result = app.run()
    finally:
        app.close_session()  # after a crash too: disarm, complete the recording
    code = app.return_code
    return code if code is not None else (result or 0)
