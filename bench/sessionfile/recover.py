"""Recovery: a session file cut short (a crash, a full disk) or damaged inside rewritten into a
complete one, with what could not be read named in its ``recovery`` metadata record."""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Header, Metadata, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from bench.errors import UsageError
from bench.inputs import output_refusal
from bench.sessionfile.metadata import metadata_strings
from bench.sessionfile.scan import DamagedRegion, MessageRun, Scanner, with_orphans

__all__ = ["RecoverReport", "recover_session"]


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover_session` recovered."""

    source: Path
    output: Path
    source_complete: bool  # the source was read to its end with nothing lost
    damage: str | None  # what was lost: each region skipped, and the truncation
    messages: int
    topic_counts: dict[str, int]
    start_log_time_ns: int | None
    end_log_time_ns: int | None
    bytes_in: int
    bytes_out: int
    source_truncated: bool = False  # the source ends (or nothing readable follows) early
    damaged: tuple[DamagedRegion, ...] = ()  # the regions of the source skipped

    @property
    def span_s(self) -> float:
        """Recovered time span on the OBC clock, s (0 when nothing was recovered)."""
        if self.start_log_time_ns is None or self.end_log_time_ns is None:
            return 0.0
        return (self.end_log_time_ns - self.start_log_time_ns) / 1e9


def recover_session(
    path: str | os.PathLike[str],
    out_path: str | os.PathLike[str] | None = None,
    *,
    overwrite: bool = False,
) -> RecoverReport:
    """Rewrite ``path`` (typically cut short by a crash) into a complete, indexed MCAP file at
    ``out_path`` (default: ``<name>.recovered.mcap`` beside it), keeping every record that can
    be read (up to a truncation; past a damaged chunk or region, with the chunks after it) and
    adding a ``recovery`` metadata record that says what was lost (``damage``, and ``damaged``:
    each region skipped, as JSON). Never writes over ``path``; refuses an existing ``out_path``
    unless ``overwrite``."""
    source = Path(path)
    output = Path(out_path) if out_path is not None else source.with_suffix(".recovered.mcap")
    scanner = Scanner(source)  # first: an unreadable source (a symlink loop too) is named
    refusal = output_refusal(
        output, source, overwrite=overwrite, what="the session being recovered", option="--output"
    )
    if refusal is not None:
        raise UsageError(refusal)
    temp = output.with_name(f".{output.name}.{os.getpid()}.tmp")
    counts: dict[str, int] = {}
    first: int | None = None
    last: int | None = None
    orphans = 0  # messages of channels whose records were not read
    damage: str | None = None
    try:
        with open(temp, "wb") as stream:
            writer = Writer(
                stream,
                chunk_size=4 * 1024 * 1024,
                compression=CompressionType.ZSTD,
                index_types=IndexType.ALL,
            )
            started = False
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            topics: dict[int, str] = {}
            for record in scanner:
                if not started:
                    _start_like(writer, scanner.header)
                    started = True
                if type(record) is MessageRun:
                    records = record.records
                    columns = (
                        records["channel"].tolist(),
                        records["log_time"].tolist(),
                        records["publish_time"].tolist(),
                        records["sequence"].tolist(),
                    )
                    for i, (channel_id, log_time, publish_time, sequence) in enumerate(
                        zip(*columns, strict=True)
                    ):
                        new_id = channel_ids.get(channel_id)
                        if new_id is None:
                            orphans += 1
                            continue
                        data = record.payload(i)
                        writer.add_message(new_id, log_time, data, publish_time, sequence)
                        topic = topics[channel_id]
                        counts[topic] = counts.get(topic, 0) + 1
                        first = log_time if first is None else min(first, log_time)
                        last = log_time if last is None else max(last, log_time)
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_ids.get(record.schema_id, 0),
                            dict(record.metadata),
                        )
                        topics[record.id] = record.topic
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
            if not started:
                _start_like(writer, scanner.header)
            total = sum(counts.values())
            damage = with_orphans(scanner.damage, orphans)  # their channels' records were lost
            writer.add_metadata(
                "recovery",
                metadata_strings(
                    {
                        "source": str(source),
                        "source_complete": scanner.complete,
                        "source_truncated": scanner.truncated,
                        "damage": damage or "",
                        "damaged": [region.as_dict() for region in scanner.damaged],
                        "messages": total,
                        "start_log_time_ns": first if first is not None else "",
                        "end_log_time_ns": last if last is not None else "",
                        "recovered_host_time_ns": time.time_ns(),
                    }
                ),
            )
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temp, output)
    except BaseException:
        with contextlib.suppress(OSError):
            temp.unlink()
        raise
    return RecoverReport(
        source=source,
        output=output,
        source_complete=scanner.complete,
        damage=damage,
        messages=sum(counts.values()),
        topic_counts=counts,
        start_log_time_ns=first,
        end_log_time_ns=last,
        bytes_in=scanner.size,
        bytes_out=output.stat().st_size,
        source_truncated=scanner.truncated,
        damaged=tuple(scanner.damaged),
    )


def _start_like(writer: Writer, header: Header | None) -> None:
    profile = header.profile if header is not None else ""
    library = header.library if header is not None else ""
    writer.start(profile, f"{library}; recovered by {LIBRARY_IDENTIFIER}")
