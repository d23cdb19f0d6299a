"""afc-bench: the operator application for the aerofin actuator test bench.

The headless core (link, streaming, recording, analysis, export, cli) never imports textual;
``bench.tui`` is the only place that may.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("afc-bench")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
