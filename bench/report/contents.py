"""What the report picks out of a results document (:mod:`bench.results`): the square-wave
tests grouped per name and repetition (one entry per controller), the sweeps, and how the
controllers are named and coloured. The figures, the comparison with the paper and the HTML
all read the results through these."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from bench.results import (
    AmplitudeMap,
    ResultsDocument,
    SquareResult,
    SweepComparisonResult,
    SweepResult,
    TestResult,
)

#: How the report names the controllers (results use ``pid`` and ``mpid``).
CONTROLLER_LABELS = {"pid": "PID", "mpid": "modified PID"}
_COLORS = {"pid": "tab:blue", "mpid": "tab:red"}
_OTHER_COLORS = ("tab:green", "tab:purple", "tab:orange", "tab:brown")

DIRECTIONS = ("rising", "falling")


def label(controller: str) -> str:
    return CONTROLLER_LABELS.get(controller, controller)


def color(controller: str, index: int) -> str:
    return _COLORS.get(controller, _OTHER_COLORS[index % len(_OTHER_COLORS)])


def ordered(controllers: Iterable[str]) -> list[str]:
    """PID first, then the modified PID, then anything else in the given order."""
    names = list(controllers)
    rank = {"pid": 0, "mpid": 1}
    return sorted(names, key=lambda c: (rank.get(c, 2), names.index(c)))


def titled(name: str, repetition: int) -> str:
    """A test's name as the report shows it: ``name``, or ``name #2`` for a repetition."""
    return name + (f" #{repetition}" if repetition > 1 else "")


def controller_of(test: TestResult) -> str:
    """The controller of a single-controller test (a version-1 entry names it in its run)."""
    if test.controller is not None:
        return test.controller
    return test.run.controller if test.run is not None else "unknown"


def square_of(test: TestResult, signal: str = "fin") -> SquareResult | None:
    """A square test's metrics of ``signal`` (``fin`` or ``motor_side``); None if not
    measured (the test failed before its analysis)."""
    result = test.signal(signal)
    return result if isinstance(result, SquareResult) else None


@dataclass
class SquareGroup:
    """The square tests of one name and repetition: one entry per controller."""

    name: str
    repetition: int
    entries: dict[str, TestResult] = field(default_factory=dict)

    @property
    def title(self) -> str:
        return titled(self.name, self.repetition)

    def controllers(self) -> list[str]:
        return ordered(self.entries)


@dataclass(frozen=True)
class Sweep:
    """A sweep test (or one amplitude of an amplitude map) with its per-controller results."""

    title: str
    test: TestResult
    controllers: Mapping[str, SweepResult]
    amplitude_deg: float = math.nan
    comparison: SweepComparisonResult | None = None
    method: str = "stepped"

    def ordered(self) -> list[tuple[str, SweepResult]]:
        return [(c, self.controllers[c]) for c in ordered(self.controllers)]


def square_groups(tests: Sequence[TestResult]) -> list[SquareGroup]:
    groups: dict[tuple[str, int], SquareGroup] = {}
    for test in tests:
        if test.kind != "square":
            continue
        group = groups.setdefault(
            (test.name, test.repetition), SquareGroup(test.name, test.repetition)
        )
        group.entries.setdefault(controller_of(test), test)
    return list(groups.values())


def sweeps(tests: Sequence[TestResult]) -> list[Sweep]:
    """Every sweep test with per-controller results (a failed sweep has none)."""
    out = []
    for test in tests:
        if test.kind != "sweep":
            continue
        spec = test.sweep
        method = spec.method if spec is not None else "stepped"
        title = titled(test.name, test.repetition)
        if test.amplitude_map is not None:
            for entry in test.amplitude_map.sweeps:
                out.append(
                    Sweep(
                        f"{title} at {entry.amplitude_deg:g} deg",
                        test,
                        entry.controllers,
                        entry.amplitude_deg,
                        entry.comparison,
                        method,
                    )
                )
        elif test.controllers:
            amplitude = spec.amplitude_deg if spec is not None else math.nan
            out.append(Sweep(title, test, test.controllers, amplitude, test.comparison, method))
    return out


def amplitude_maps(tests: Sequence[TestResult]) -> list[tuple[str, TestResult, AmplitudeMap]]:
    """Every sweep test that is an amplitude map: (title, test, map)."""
    return [
        (titled(test.name, test.repetition), test, test.amplitude_map)
        for test in tests
        if test.kind == "sweep" and test.amplitude_map is not None
    ]


def emulated(document: ResultsDocument, session_info: Mapping[str, str]) -> bool | None:
    """Whether the data come from the emulated OBC: the session's own record when it has one,
    else the results' OBC identity."""
    recorded = session_info.get("emulated")
    if recorded in ("true", "false"):
        return recorded == "true"
    return document.obc.emulated
