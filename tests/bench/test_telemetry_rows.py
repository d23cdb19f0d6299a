"""The compact telemetry rows a test captures (bench/telemetry.py RawRows)."""

from __future__ import annotations

import threading

import numpy as np

import protocol as p
from bench.telemetry import ROW_BLOCK, RawRows, frame_rows, raw_rows


def _frame(tick: int) -> p.Telemetry:
    return p.Telemetry(tick, tick % 7, tick * 3, 100 + tick % 50, -tick % 9, 5, 6, 1, 0x10)


def test_rows_read_in_pieces_while_they_are_added_are_the_rows_added():
    rows = RawRows()
    frames = [_frame(4 * k) for k in range(3 * ROW_BLOCK + 17)]
    seen: list[np.ndarray] = []
    done = threading.Event()

    def reader() -> None:
        start = 0
        while not done.is_set() or start < rows.count:
            part = rows.table(start)
            start += len(part)
            seen.append(part)

    thread = threading.Thread(target=reader)
    thread.start()
    for k, frame in enumerate(frames):
        rows.add(frame_rows(frame, 1000 + k))
    done.set()
    thread.join(10)
    table = np.concatenate(seen)
    assert table[:, 0].tolist() == [f.tick for f in frames]  # each row once, in order
    assert table[:, -1].tolist() == [1000 + k for k in range(len(frames))]
    raw, hosts = rows.columns()
    assert [tuple(row) for row in zip(*(raw[c] for c in raw), strict=True)] == [
        tuple(f) for f in frames
    ]
    assert hosts.tolist() == table[:, -1].tolist()


def test_a_full_rate_frame_gives_its_four_samples_ending_at_its_tick():
    samples = tuple(p.TelemetrySample(10 * k, k, 2, 3, 4, 5, 0) for k in range(4))
    frame = p.TelemetryFull(400, 1, samples)
    raw, hosts = raw_rows([frame], [77])
    assert raw["tick"].tolist() == [397, 398, 399, 400]
    assert raw["ref_mdeg"].tolist() == [0, 10, 20, 30]
    assert raw["state"].tolist() == [1] * 4 and hosts.tolist() == [77] * 4
