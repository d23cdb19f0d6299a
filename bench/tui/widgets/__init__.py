"""The UI's widgets: panels, plots, forms and results (see each module)."""

from bench.tui.plotting import braille_cells, nice_limit
from bench.tui.widgets.results import metrics_table

__all__ = ["braille_cells", "metrics_table", "nice_limit"]
