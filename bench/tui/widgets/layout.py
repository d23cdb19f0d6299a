"""Containers that draw nothing of their own (no border, no content: their background only).

Textual redraws every widget beneath a changed region whole, line by line through its styles,
before the changed widget covers it; the console's trace changes twenty times a second under the
screen, the body, the centre column and the plot column. These are ``BLANK`` widgets: beneath a
redraw each is one blank strip of its background, not its every line restyled. A container that
gets a border (the plot boxes, the panels) must not be one of these.
"""

from __future__ import annotations

from textual.containers import Horizontal, Vertical


class Row(Horizontal):
    """A Horizontal with no border or content of its own."""

    BLANK = True


class Column(Vertical):
    """A Vertical with no border or content of its own."""

    BLANK = True
