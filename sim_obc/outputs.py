"""The rule for the files the sim-obc commands write: never over one of their inputs, and
never over an existing file unless told to (``--force``): a recording or a hand-written
parameter file given as ``--out`` by mistake is not lost."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path


def output_refusal(out: Path, inputs: Iterable[Path], *, force: bool) -> str | None:
    """Why ``out`` may not be written, or None: it is one of ``inputs`` (through a link too;
    a directory among them stands for every file in it), or it exists and not ``force``."""
    if not os.path.lexists(out):
        return None
    for source in inputs:
        candidates = sorted(source.iterdir()) if source.is_dir() else [source]
        for candidate in candidates:
            try:
                same = os.path.samefile(out, candidate)
            except OSError:  # missing, or a dangling link: not this input
                same = False
            if same:
                return f"--out {out} is an input of this command ({candidate}): choose another"
    if not force:
        return f"--out {out} exists: choose another, or give --force to replace it"
    return None
