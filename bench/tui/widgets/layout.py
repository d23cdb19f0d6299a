"""Containers that draw nothing of their own (no border, no content: their background only).

Textual redraws every widget beneath a changed region whole, line by line through its styles,
before the changed widget covers it; the console's trace changes twenty times a second under the
screen, the body, the centre column and the plot column. These are ``BLANK`` widgets: beneath a
redraw each is one blank strip of its background, not its every line restyled. A container that
gets a border (the plot boxes, the panels) must not be one of these: the plot boxes are
``Box``, which keep their lines instead (``KeepsLines``).
"""

from __future__ import annotations

from typing import Any

from textual.containers import Horizontal, Vertical
from textual.geometry import Region
from textual.strip import Strip


class Row(Horizontal):
    """A Horizontal with no border or content of its own."""

    BLANK = True


class Column(Vertical):
    """A Vertical with no border or content of its own."""

    BLANK = True


class KeepsLines:
    """Mixin for a widget whose look changes only when it is refreshed (new content, a new
    title, a style or size change): the compositor asks every widget under a changed region for
    its lines on every redraw (a plot's box under the plot, the panels beside a changed number),
    and Textual works out each one's styles again each time; these lines are kept until then."""

    _kept: tuple[Any, list[Strip]] | None = None

    def render_lines(self, crop: Region) -> list[Strip]:
        key = (crop, self.size)  # type: ignore[attr-defined]
        kept = self._kept
        if kept is None or kept[0] != key:
            lines = super().render_lines(crop)  # type: ignore[misc]
            self._kept = kept = (key, lines)
        return kept[1]

    def refresh(self, *regions: Region, **kwargs: Any) -> Any:
        self._kept = None
        return super().refresh(*regions, **kwargs)  # type: ignore[misc]

    def notify_style_update(self) -> None:
        self._kept = None
        super().notify_style_update()  # type: ignore[misc]


class Box(KeepsLines, Vertical):
    """A Vertical with a border and title around what it holds (a plot), its own lines kept."""
