"""A progress line: a bar and the percentage in one Static, redrawn without a re-layout (the
stock ProgressBar re-lays out the whole screen as its percentage changes) and only when what it
shows changes."""

from __future__ import annotations

from typing import Any

from rich.text import Text
from textual.widgets import Static

BAR_STYLE, TRACK_STYLE = "bold green", "grey30"


class ProgressLine(Static):
    """``set(fraction)``: the bar fills the widget's width, the percentage at its end."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__("", *args, **kwargs)
        self.fraction: float | None = None
        self._shown: tuple[int, int] | None = None

    def set(self, fraction: float | None) -> None:
        self.fraction = None if fraction is None else min(max(fraction, 0.0), 1.0)
        self._draw()

    def on_resize(self) -> None:
        self._shown = None
        self._draw()

    def _draw(self) -> None:
        width = max(self.size.width - 5, 1)
        fraction = self.fraction or 0.0
        filled = round(fraction * width)
        key = (filled, round(fraction * 100))
        if key == self._shown:
            return
        self._shown = key
        text = Text(no_wrap=True)
        text.append("━" * filled, BAR_STYLE)
        text.append("━" * (width - filled), TRACK_STYLE)
        text.append(f"{key[1]:4d}%")
        self.update(text, layout=False)
