"""The console's event log (the events panel and the Log tab)."""

from __future__ import annotations

import asyncio

from textual.app import App, ComposeResult

from bench.tui.widgets.panels import EventLog


class LogApp(App[None]):
    def compose(self) -> ComposeResult:
        yield EventLog(id="log", wrap=True, markup=False, min_width=20)


def test_the_event_log_wraps_its_lines_again_when_its_width_changes():
    """A line written at one width is wrapped again at the next (a hidden tab shown, the
    terminal resized): all of it stays in sight, none of it runs past the edge."""
    message = "input refused: amplitude: must be within (0, 5] deg (the fin limit), got 10"

    async def main() -> None:
        app = LogApp()
        async with app.run_test(size=(40, 12)) as pilot:
            log = app.query_one(EventLog)
            await pilot.pause()
            log.log_event(message)
            await pilot.pause()
            narrow = ["".join(s.text for s in strip).rstrip() for strip in log.lines]
            await pilot.resize_terminal(78, 12)
            await pilot.pause()
            await pilot.pause()
            wide = ["".join(s.text for s in strip).rstrip() for strip in log.lines]
            await pilot.resize_terminal(30, 12)
            await pilot.pause()
            await pilot.pause()
            again = ["".join(s.text for s in strip).rstrip() for strip in log.lines]
        assert len(narrow) > 2 and len(wide) == 2 and len(again) > len(narrow), (narrow, wide)
        for lines, width in ((narrow, 40), (wide, 78), (again, 30)):
            assert " ".join(lines).endswith(message), lines
            assert max(len(line) for line in lines) <= width - 2, lines  # no line past the edge

    asyncio.run(main())
