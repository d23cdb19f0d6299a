"""The help screen: every key and what it does where, and where the session records."""

from __future__ import annotations

from typing import ClassVar

from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Static

#: (keys, what they do): the app's bindings, in the order the help lists them
KEYS: tuple[tuple[str, str], ...] = (
    ("F12, Ctrl+X", "E-STOP: sent at once, latched until Reset; motor current cut, the fin free"),
    ("Esc", "Stop the test, sweep or campaign: the fin returns to rest, then DISARM"),
    ("F9", "Reset a latched E-STOP or fault (DISARM); shown only while one is latched"),
    ("F5, Enter", "Start the test / sweep / campaign of the tab shown"),
    ("F2 F3 F4 F6", "the Test, Sweep, Campaign and Controller tabs"),
    ("Browse…", "on the Campaign tab: pick a campaign file in a file tree (Esc closes it)"),
    ("F7", "pause / resume the trace (nothing is lost: the recording never pauses)"),
    ("← →", "move a paused trace back and forth (when no field has the focus)"),
    ("F8", "the trace's window: 2, 10, 60 s"),
    ("F10", "zoom: the trace over the whole screen, then the tabs, then back"),
    ("Ctrl+N", "add an operator note to the session recording"),
    ("Ctrl+O", "replay a recorded session (scrub it, analyse a span)"),
    ("Ctrl+R / Ctrl+L", "the Results and Log tabs"),
    ("Tab, Shift+Tab", "move between fields; Space or Enter picks a radio button or box"),
    ("F1, ?", "this help (? when no field has the focus)"),
    ("Ctrl+P", "the command palette: every action by name"),
    ("Ctrl+Q, Ctrl+C", "quit: stop any test, fin to rest, DISARM, close the recording"),
)


class HelpScreen(ModalScreen[None]):
    """Keys and context; F1, Enter or q close it (Esc too when nothing is running)."""

    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("f1", "dismiss", "Close help", key_display="F1", priority=True),
        Binding("enter,q", "dismiss", "Close help", show=False),
    ]

    def __init__(self, context: str = "") -> None:
        super().__init__()
        self.context = context

    def compose(self) -> ComposeResult:
        table = Table.grid(padding=(0, 2))
        table.add_column(style="bold", no_wrap=True)
        table.add_column()
        for keys, text in KEYS:
            table.add_row(keys, text)
        with VerticalScroll(id="help"):
            yield Static(Text("afc-bench help: the keys", "bold underline"))
            yield Static(table)
            yield Static(
                "No printable key is a global key: typing into a field never triggers one, and "
                "the safety keys (F12, Esc, F9, Ctrl+Q) work whatever has the focus."
            )
            if self.context:
                yield Static(Text(self.context, "grey62"))
            yield Static(Text("F1, Enter or q closes this help", "italic"))

    def action_dismiss(self, result: None = None) -> None:  # type: ignore[override]
        self.dismiss(result)
