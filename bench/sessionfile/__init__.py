"""The session file: one MCAP file per bench session, its format, writer and readers.

- :mod:`bench.sessionfile.format`: topics, schemas, message layouts and their codecs, the
  constants both sides share; :mod:`bench.sessionfile.metadata`: the metadata records;
  :mod:`bench.sessionfile.summary`: the writer's tally of what it wrote (``recording_end``),
  from which ``bench info`` answers for a complete file without decoding it.
- Writing: :mod:`bench.sessionfile.writer` (:class:`~bench.sessionfile.writer.Recorder`, the
  link's sink, and its writer thread), :mod:`bench.sessionfile.encode` (what it stores: the
  deduplicated raw bytes, batches, JSON payloads), :mod:`bench.sessionfile.mcapwriter` (mcap's
  Writer at zstd level 19).
- Reading: :mod:`bench.sessionfile.scan` (records up to the damage, messages in runs),
  :mod:`bench.sessionfile.reader` (:func:`~bench.sessionfile.reader.read_session`,
  :class:`~bench.sessionfile.reader.Session`, :func:`~bench.sessionfile.reader.session_info`)
  with what it keeps per channel (:mod:`bench.sessionfile.channels`) and gives
  (:mod:`bench.sessionfile.model`), :mod:`bench.sessionfile.frames` (the telemetry columns,
  the frames re-encoded), :mod:`bench.sessionfile.rawstream` (the raw bytes put back together),
  :mod:`bench.sessionfile.recover` (:func:`~bench.sessionfile.recover.recover_session`).

The reading side never imports the writing side (``tests/test_import_boundaries.py``); this
package imports neither, so that importing one loads only what it needs.
"""
