"""The input files the bench reads whole, and how large each may be.

A campaign file, a CSV profile and a results document are read into memory at once; a file far
beyond any real one (a wrong path, a log picked by mistake, a results.json of a runaway tool)
is refused up front with its size and the cap, not left to fill the memory. The caps are far
above real files: a campaign written by hand is a few kB; an hour of 2 kHz setpoints as CSV
(the longest test, ``bench.setpoints.MAX_DURATION_S``) is about 80 MB; the paper's campaign
writes a results.json of about 1 MB. Session files are not read this way (they are as long as
the recording).

An input is never written over: :func:`output_refusal` says why a command's output may not be
written (it is the command's input, through a link too, or it exists and ``--force`` was not
given). The emulator's commands keep the same rule (``sim_obc.outputs``: bench and sim_obc
share no code but the protocol).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Final

__all__ = [
    "MAX_CAMPAIGN_BYTES",
    "MAX_PROFILE_BYTES",
    "MAX_RESULTS_BYTES",
    "InputTooLarge",
    "output_refusal",
    "read_capped",
    "too_large",
]

MAX_CAMPAIGN_BYTES: Final = 1_000_000
MAX_PROFILE_BYTES: Final = 200_000_000
MAX_RESULTS_BYTES: Final = 200_000_000


class InputTooLarge(Exception):
    """Raised by :func:`read_capped`; its text says the size and the cap."""


def too_large(path: str | os.PathLike[str], max_bytes: int, what: str) -> str | None:
    """Why ``path`` is not read, if it is a file larger than ``max_bytes`` (None if it is not,
    or cannot be looked at: reading it then says why; a pipe has no size: read it with
    :func:`read_capped`)."""
    try:
        size = os.stat(path).st_size
    except OSError:
        return None
    if size <= max_bytes:
        return None
    return f"{size / 1e6:.1f} MB, more than the {max_bytes / 1e6:g} MB a {what} may be"


def read_capped(path: str | os.PathLike[str], max_bytes: int, what: str) -> bytes:
    """The bytes of ``path`` (a file, a pipe, a device), at most ``max_bytes``; InputTooLarge
    beyond (OSError if it cannot be read)."""
    problem = too_large(path, max_bytes, what)
    if problem is not None:
        raise InputTooLarge(problem)
    with open(path, "rb") as handle:
        data = handle.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise InputTooLarge(f"more than the {max_bytes / 1e6:g} MB a {what} may be")
    return data


def output_refusal(
    target: Path, source: Path, *, overwrite: bool, what: str, option: str
) -> str | None:
    """Why ``target`` may not be written, or None: it is ``source`` (through a link too:
    ``what`` names it, e.g. "the session being exported"), it cannot be looked at (a link
    loop), or it exists and not ``overwrite``. ``option`` is the command's option for it."""
    if not os.path.lexists(target):
        return None
    try:
        same = os.path.samefile(target, source)
    except OSError as error:
        if error.errno != errno.ENOENT:  # a dangling link is not the source; a loop is no file
            return f"{target}: cannot write there: {error.strerror or error}"
        same = False
    if same:
        return f"{target} is {what}: choose another {option}"
    if not overwrite:
        return f"{target} exists: choose another {option}, or give --force to replace it"
    return None
