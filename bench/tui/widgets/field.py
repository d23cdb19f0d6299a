"""A text field whose editing keys act in the order they were typed.

Textual (8.2; Textualize/textual#6605, open) inserts a typed character in ``Input._on_key``
but runs a bound key (Backspace, Delete, the arrows, Home, End, Ctrl+W ...) only once its key
event has bubbled up to the app, through the message queue of every container in between.
Deep in a form, and sooner on a busy laptop, a character typed right after a Backspace is
inserted before the Backspace acts: End, three Backspaces and "5" sent in one burst to the
console's amplitude field (which held "10") left it empty 4 times in 6 (tmux, 80x24, beside a
CI run), the "5" typed and then deleted.

:class:`Field` runs its own bindings as the key reaches it, as the app would have in its first
binding namespace (the focused widget's), and stops the event there. Priority bindings (E-STOP,
quit, the tabs' keys), which the app checks before a key reaches the field, and the bindings of
the containers are unchanged.
"""

from __future__ import annotations

from textual import events
from textual.widgets import Input


class Field(Input):
    """An :class:`~textual.widgets.Input` that keeps typed keys in order (see the module)."""

    async def _on_key(self, event: events.Key) -> None:
        await super()._on_key(event)  # a printable character: inserted (and stopped) there
        if event.is_printable:
            return
        for binding in self._bindings.key_to_bindings.get(event.key, ()):
            if not binding.priority and await self.app.run_action(binding.action, self):
                event.stop()
                event.prevent_default()
                return
