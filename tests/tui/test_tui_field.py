"""Text fields keep typed keys in order, however deep in a form (Textualize/textual#6605)."""

from __future__ import annotations

import asyncio

import pytest
from textual import events
from textual.app import App, ComposeResult
from textual.containers import Container
from textual.widget import Widget
from textual.widgets import Input

from bench.tui.widgets.field import Field

# End, three Backspaces and "5" in one burst, on a field holding "10": what a quick operator
# (or a slow laptop) sends to the console's amplitude field.
BURST = (("end", None), *(("backspace", None),) * 3, ("5", "5"))


class DeepForm(App[None]):
    """A field ten containers deep, as the console's fields sit in its tabs, forms and rows."""

    def __init__(self, field_class: type[Input]) -> None:
        super().__init__()
        self.field_class = field_class

    def compose(self) -> ComposeResult:
        field: Widget = self.field_class("10", id="amplitude")
        for _ in range(10):
            field = Container(field)
        yield field


def _type_burst(field_class: type[Input]) -> str:
    async def main() -> str:
        app = DeepForm(field_class)
        async with app.run_test() as pilot:
            field = app.query_one("#amplitude", Input)
            field.focus()
            field.cursor_position = 1  # where a click in the field left it
            await pilot.pause()
            for key, character in BURST:  # posted at once, as a terminal delivers a burst
                app.post_message(events.Key(key, character))
            for _ in range(5):
                await pilot.pause()
            return field.value

    return asyncio.run(main())


def test_a_burst_of_editing_keys_and_a_digit_acts_in_order():
    assert _type_burst(Field) == "5"


def test_textuals_own_input_reorders_the_burst():
    """The upstream behaviour the Field works around: when this starts failing, Textual has
    fixed it (PR #6631) and Field can go."""
    got = _type_burst(Input)
    if got == "5":
        pytest.fail("Textual's Input keeps the order now: bench.tui.widgets.field.Field can go")
    assert got == ""  # "5" inserted at the cursor first, then End and the Backspaces
