"""What a complete session file says about itself at its end, so that ``bench info`` need not
decode it: the writer tallies every topic and the telemetry ticks as it writes them
(:class:`SessionTally`), into the ``recording_tally`` metadata record; the reader takes the same
figures from there (:func:`recorded_tally`) when the file is whole and the counts agree with
MCAP's own statistics, and otherwise from the messages.

The writer and the reader compute the telemetry holes with one function,
:func:`telemetry_holes`, and a batch item's log time as the reader decodes it (1 us deltas from
its batch message's log time, ``format._item_times``) with :func:`encoded_item_times`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Final

import numpy as np

from protocol.messages import SAMPLES_PER_FULL_FRAME

__all__ = [
    "TALLY_RECORD",
    "Hole",
    "RecordedTally",
    "SessionTally",
    "TelemetryTally",
    "TopicTally",
    "encoded_item_times",
    "recorded_tally",
    "telemetry_holes",
]

# the metadata record of the tally (written at the end, beside ``recording_end``) and its
# keys (JSON values); ``bench info`` shows what it says, not the record itself
TALLY_RECORD: Final = "recording_tally"
TOPICS_KEY: Final = "topics"
TELEMETRY_KEY: Final = "telemetry"

# (start ns, end ns, reason) on the OBC clock
Hole = tuple[int, int, str]


def telemetry_holes(ticks: np.ndarray, profile: np.ndarray, ns_per_tick: int) -> list[Hole]:
    """Every jump of the telemetry tick between consecutive rows other than one sample (a
    standard frame every ``SAMPLES_PER_FULL_FRAME`` ticks, a full-rate row every tick; the
    later row's profile says which). ``ticks`` are session-long (unwrapped). A tick that goes
    back (the OBC restarted) is a zero-length hole at the new tick."""
    if len(ticks) < 2:
        return []
    ticks = ticks.astype(np.int64, copy=False)
    step = np.where(profile[1:] == 1, 1, SAMPLES_PER_FULL_FRAME)
    diff = np.diff(ticks)
    holes: list[Hole] = []
    for i in np.flatnonzero((diff > step) | (diff <= 0)).tolist():
        before, after = int(ticks[i]), int(ticks[i + 1])
        if after <= before:
            reason = f"OBC tick went back from {before} to {after} (restart?)"
            holes.append((after * ns_per_tick, after * ns_per_tick, reason))
        else:
            missing = (after - before) // int(step[i]) - 1
            reason = f"{missing} telemetry sample(s) missing"
            holes.append((before * ns_per_tick, after * ns_per_tick, reason))
    return holes


def encoded_item_times(log_ns: np.ndarray) -> np.ndarray:
    """The log times of one batch message's items as a reader decodes them: the batch's log
    time (its first item's, exact) plus 1 us steps."""
    first = int(log_ns[0])
    return first + 1000 * (log_ns // 1000 - first // 1000)


@dataclass
class TopicTally:
    """One topic as written: MCAP messages and their log-time span; batch topics also their
    items (setpoints, reads, writes, CAN frames), bytes and the items' log-time span."""

    messages: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    items: int = 0
    bytes: int = 0
    first_item_log_time_ns: int | None = None
    last_item_log_time_ns: int | None = None

    def add_messages(self, log_times_ns: Any) -> None:
        times = np.asarray(log_times_ns, dtype=np.int64)
        if not len(times):
            return
        self.messages += len(times)
        self.first_log_time_ns = _lower(self.first_log_time_ns, int(times.min()))
        self.last_log_time_ns = _upper(self.last_log_time_ns, int(times.max()))

    def add_items(self, item_log_times_ns: np.ndarray, byte_count: int = 0) -> None:
        if not len(item_log_times_ns):
            return
        self.items += len(item_log_times_ns)
        self.bytes += byte_count
        first, last = int(item_log_times_ns.min()), int(item_log_times_ns.max())
        self.first_item_log_time_ns = _lower(self.first_item_log_time_ns, first)
        self.last_item_log_time_ns = _upper(self.last_item_log_time_ns, last)


@dataclass
class TelemetryTally:
    """The telemetry rows as written: how many, their profiles, first and last tick, and the
    holes between consecutive rows (:func:`telemetry_holes`)."""

    samples: int = 0
    profiles: list[int] = field(default_factory=list)
    first_tick: int | None = None
    last_tick: int | None = None
    last_profile: int | None = None
    holes: list[Hole] = field(default_factory=list)

    def add(self, ticks: np.ndarray, profile: np.ndarray, ns_per_tick: int) -> None:
        if not len(ticks):
            return
        ticks = ticks.astype(np.int64, copy=False)
        if self.last_tick is not None and self.last_profile is not None:  # across chunks
            joined = np.concatenate(([self.last_tick], ticks))
            joined_profile = np.concatenate(([self.last_profile], profile))
            self.holes += telemetry_holes(joined, joined_profile, ns_per_tick)
        else:
            self.first_tick = int(ticks[0])
            self.holes += telemetry_holes(ticks, profile, ns_per_tick)
        self.samples += len(ticks)
        self.profiles = sorted(set(self.profiles) | set(np.unique(profile).tolist()))
        self.last_tick, self.last_profile = int(ticks[-1]), int(profile[-1])


@dataclass
class SessionTally:
    """What the writer knew of the file it wrote, by topic key and telemetry."""

    topics: dict[str, TopicTally] = field(default_factory=dict)
    telemetry: TelemetryTally = field(default_factory=TelemetryTally)

    def metadata(self, topic_names: Mapping[str, str]) -> dict[str, Any]:
        """The ``recording_tally`` record's entries (topics by topic name)."""
        telemetry = asdict(self.telemetry)
        del telemetry["last_profile"]
        return {
            TOPICS_KEY: {topic_names[key]: asdict(t) for key, t in sorted(self.topics.items())},
            TELEMETRY_KEY: telemetry,
        }


@dataclass(frozen=True)
class RecordedTally:
    """The tally a ``recording_tally`` record carries, as the reader takes it."""

    topics: dict[str, TopicTally]  # by topic name
    telemetry: TelemetryTally


def recorded_tally(metadata: Mapping[str, Mapping[str, str]]) -> RecordedTally | None:
    """The writer's tally from the session's metadata; None if it has none or it does not
    parse (a file written without it, or by another tool)."""
    end = metadata.get(TALLY_RECORD, {})
    if TOPICS_KEY not in end or TELEMETRY_KEY not in end:
        return None
    try:
        topics = {str(name): TopicTally(**t) for name, t in json.loads(end[TOPICS_KEY]).items()}
        telemetry = dict(json.loads(end[TELEMETRY_KEY]))
        telemetry["holes"] = [(int(a), int(b), str(r)) for a, b, r in telemetry["holes"]]
        return RecordedTally(topics, TelemetryTally(**telemetry))
    except (TypeError, ValueError, KeyError, AttributeError):
        return None


def _lower(current: int | None, value: int) -> int:
    return value if current is None else min(current, value)


def _upper(current: int | None, value: int) -> int:
    return value if current is None else max(current, value)
