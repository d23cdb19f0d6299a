"""``python -m study STUDY.toml``: the same as ``sim-obc study STUDY.toml``."""

import sys

from study.cli import main

sys.exit(main())
