"""The runner shared by the fuzz targets: counts inputs and escapes, keeps each escape's input,
and prints ``fuzz_inputs=<n> fuzz_escapes=<n>`` as the last line of stdout when libFuzzer ends
(a target may put counters of its own before them on that line: the decoder's
``wrongly_accepted=<n>``).

An *escape* is an input on which a target's ``check`` failed: an exception the code under test
must never raise (anything but the documented error types, which each target catches), or an
oracle's failure (:class:`OracleFailure`; a frame accepted that the input did not hold is a
:class:`WronglyAccepted`, counted on its own as well). An escape does not stop the run: it is
counted, its traceback printed once per distinct signature (type and innermost frame of ours),
and its input kept under ``fuzz/crashes/<target>/`` (a few per signature). Before the last line
stderr has the breakdown: ``exceptions=<n> oracle_failures=<n>``. The process then exits 1 if
there was any escape, else with libFuzzer's status (0 after a clean run).

libFuzzer ends the process with C ``exit()`` (``-runs``, ``-max_total_time``), which runs no
Python ``atexit`` handler; the summary is therefore registered with the C library's
``__cxa_atexit``, which ``exit()`` does run.

Flags of ours (every other argument goes to libFuzzer):

``--minimize=FILE``
    shrink an escape's input to a smaller one with the same signature (removing byte runs), write
    it beside FILE as ``<FILE>.min`` and print the traceback; no fuzzing.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import atheris

FUZZ_DIR = Path(__file__).resolve().parent
REPO = FUZZ_DIR.parent
# keep this many inputs per distinct escape: enough to see a pattern, not thousands of files
KEPT_PER_SIGNATURE = 3
MINIMIZE_BUDGET_S = 120.0


class OracleFailure(AssertionError):
    """A target's oracle found wrong output (no exception from the code under test)."""


class WronglyAccepted(OracleFailure):
    """The stream decoder accepted a frame that the input did not contain as a valid frame."""


def signature(error: BaseException) -> str:
    """``Type at file:line (function)`` of the innermost frame in this repository outside
    fuzz/ (else the innermost frame): the same bug reached by different inputs shares it."""
    frames = traceback.extract_tb(error.__traceback__)
    ours = [
        f
        for f in frames
        if f.filename.startswith(str(REPO)) and not f.filename.startswith(str(FUZZ_DIR))
    ]
    frame = (ours or frames or [None])[-1]
    where = "?"
    if frame is not None:
        path = Path(frame.filename)
        name = path.relative_to(REPO) if path.is_relative_to(REPO) else path.name
        where = f"{name}:{frame.lineno} ({frame.name})"
    return f"{type(error).__name__} at {where}"


class Runner:
    def __init__(
        self,
        target: str,
        check: Callable[[bytes], None],
        artifacts: Callable[[], dict[str, bytes]] | None = None,
    ) -> None:
        self.target = target
        self.check = check
        # extra files that show an escape better than the fuzz input (a session target's
        # damaged .mcap, a campaign target's .toml), written beside it
        self.artifacts = artifacts
        self.crash_dir = Path(os.environ.get("FUZZ_CRASH_DIR", FUZZ_DIR / "crashes")) / target
        self.inputs = 0
        self.escapes = 0
        self.exceptions = 0  # escapes that are exceptions from the code under test
        self.oracle_failures = 0  # escapes that are OracleFailure (wrongly accepted among them)
        self.wrongly_accepted = 0
        self.by_signature: dict[str, int] = {}
        self.started_s = time.monotonic()

    def one_input(self, data: bytes) -> None:
        self.inputs += 1
        try:
            self.check(data)
        except Exception as error:  # an escape: counted and kept, the run goes on
            self.escapes += 1
            if isinstance(error, OracleFailure):
                self.oracle_failures += 1
                self.wrongly_accepted += isinstance(error, WronglyAccepted)
            else:
                self.exceptions += 1
            self._record(data, error)

    def _record(self, data: bytes, error: BaseException) -> None:
        sig = signature(error)
        seen = self.by_signature.get(sig, 0)
        self.by_signature[sig] = seen + 1
        if seen == 0:
            text = "".join(traceback.format_exception(error))
            print(f"\n=== fuzz escape ({self.target}): {sig}\n{text}", file=sys.stderr, flush=True)
        if seen >= KEPT_PER_SIGNATURE:
            return
        self.crash_dir.mkdir(parents=True, exist_ok=True)
        name = f"escape-{hashlib.sha1(data).hexdigest()[:16]}"
        (self.crash_dir / name).write_bytes(data)
        summary = f"{sig}\n\n" + "".join(traceback.format_exception(error))
        (self.crash_dir / f"{name}.txt").write_text(summary)
        if self.artifacts is not None:
            for suffix, content in self.artifacts().items():
                (self.crash_dir / f"{name}{suffix}").write_bytes(content)

    def summary(self, keys: tuple[str, ...] = ()) -> None:
        """The closing lines; ``keys``: the counters of ours put first on the last line."""
        elapsed_s = time.monotonic() - self.started_s
        rate = self.inputs / elapsed_s if elapsed_s > 0 else 0.0
        for sig, count in sorted(self.by_signature.items()):
            print(f"fuzz escape x{count}: {sig}", file=sys.stderr)
        print(
            f"fuzz {self.target}: {self.inputs} inputs in {elapsed_s:.1f} s "
            f"({rate:.0f}/s), {len(self.by_signature)} distinct escapes: "
            f"exceptions={self.exceptions} oracle_failures={self.oracle_failures}",
            file=sys.stderr,
            flush=True,
        )
        first = "".join(f"{key}={getattr(self, key)} " for key in keys)
        print(f"{first}fuzz_inputs={self.inputs} fuzz_escapes={self.escapes}", flush=True)


def _error_of(check: Callable[[bytes], None], data: bytes) -> BaseException | None:
    try:
        check(data)
    except Exception as error:
        return error
    return None


def minimize(check: Callable[[bytes], None], path: Path) -> int:
    """Shrink the input at ``path`` by removing runs of bytes (halving the run length) while
    the escape keeps its signature; writes ``<path>.min``."""
    data = path.read_bytes()
    error = _error_of(check, data)
    if error is None:
        print(f"{path}: no escape with this input", file=sys.stderr)
        return 2
    wanted = signature(error)
    deadline = time.monotonic() + MINIMIZE_BUDGET_S
    step = max(1, len(data) // 2)
    while step >= 1 and time.monotonic() < deadline:
        i = 0
        while i < len(data) and time.monotonic() < deadline:
            candidate = data[:i] + data[i + step :]
            error_c = _error_of(check, candidate)
            if error_c is not None and signature(error_c) == wanted:
                data = candidate
            else:
                i += step
        step //= 2
    out = path.with_name(path.name + ".min")
    out.write_bytes(data)
    final = _error_of(check, data)
    assert final is not None
    print("".join(traceback.format_exception(final)), file=sys.stderr)
    print(f"{wanted}: {path.stat().st_size} -> {len(data)} bytes in {out}", file=sys.stderr)
    return 0


def run(
    target: str,
    check: Callable[[bytes], None],
    artifacts: Callable[[], dict[str, bytes]] | None = None,
    cleanup: Callable[[], None] | None = None,
    keys: tuple[str, ...] = (),
    defaults: tuple[str, ...] = (),
) -> None:
    """The script's main: ``--minimize=FILE``, or libFuzzer with the other arguments.
    ``cleanup`` runs at the end (temporary files): Python's own ``atexit`` does not. ``keys``:
    the runner's counters printed before ``fuzz_inputs`` on the last line. ``defaults``:
    libFuzzer flags (``-name=value``) used unless the command line gives the same flag."""
    ours = [a for a in sys.argv[1:] if a.startswith("--minimize=")]
    if ours:
        status = minimize(check, Path(ours[-1].partition("=")[2]))
        if cleanup is not None:
            cleanup()
        sys.exit(status)
    given = {arg.partition("=")[0] for arg in sys.argv[1:]}
    argv = [sys.argv[0], *(d for d in defaults if d.partition("=")[0] not in given), *sys.argv[1:]]
    runner = Runner(target, check, artifacts)

    @ctypes.CFUNCTYPE(None, ctypes.c_void_p)
    def at_exit(_arg: object) -> None:
        if cleanup is not None:
            cleanup()
        runner.summary(keys)
        sys.stderr.flush()
        if runner.escapes:
            os._exit(1)  # libFuzzer's status is 0 after a clean run: an escape must fail it
        # else exit() goes on with libFuzzer's own status (nonzero for its own errors)

    run.at_exit = at_exit  # type: ignore[attr-defined]  # the callback must outlive Fuzz()
    ctypes.CDLL(None).__cxa_atexit(at_exit, None, None)
    atheris.Setup(argv, runner.one_input)
    atheris.Fuzz()
