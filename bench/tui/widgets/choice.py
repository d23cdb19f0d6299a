"""Radio buttons and check boxes whose state shows without colour: a selected radio button
holds a dot and a ticked box an X; unselected ones are empty (Textual's own draw the same glyph
in both states, told apart by colour only)."""

from __future__ import annotations

from textual.widgets import Checkbox, RadioButton


class Choice(RadioButton):
    """A radio button: ``(●)`` selected, ``( )`` not."""

    @property
    def BUTTON_INNER(self) -> str:  # type: ignore[override]
        return "●" if self.value else " "


class Tick(Checkbox):
    """A check box: ``[X]`` ticked, ``[ ]`` not."""

    @property
    def BUTTON_INNER(self) -> str:  # type: ignore[override]
        return "X" if self.value else " "
