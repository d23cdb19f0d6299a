"""The operator note: one line of text recorded in the session at the moment it is added."""

from __future__ import annotations

from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical
from textual.screen import ModalScreen
from textual.widgets import Input, Label

from bench.tui.messages import NoteAdded
from bench.tui.widgets.field import Field


class NoteScreen(ModalScreen[None]):
    """Enter records the note (an empty one is not recorded); Ctrl+N again cancels."""

    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("ctrl+n", "cancel", "Cancel", key_display="^n", priority=True),
    ]

    def compose(self) -> ComposeResult:
        with Vertical(id="note-box"):
            yield Label("Operator note for the session recording (Enter records it):")
            yield Field(placeholder="e.g. load cell re-zeroed, fin 2 fitted", id="note")
            yield Label("Ctrl+N cancels", classes="form-label")

    def on_mount(self) -> None:
        self.query_one("#note", Input).focus()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        text = event.value.strip()
        if text:
            self.app.post_message(NoteAdded(text))
        self.dismiss(None)

    def action_cancel(self) -> None:
        self.dismiss(None)
