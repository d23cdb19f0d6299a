"""Running a study on Dask: a LocalCluster on this machine's cores, or a real cluster.

The samples not yet in the store are cut into batches of ``batch_size``; each batch is one
Dask task (:func:`study.run.run_batch`: the batched simulator advances all of its samples
together). Rows are written as each batch finishes (``as_completed``), so an interrupted study
(Ctrl-C, a killed process, a lost cluster) resumes where it stopped when run again with the
same ``--out``. A task that fails as a whole (a worker lost, an unexpected error) records each
of its samples as ``failed`` with the error, and the study goes on.

Without ``scheduler`` a ``LocalCluster`` is started with one single-threaded worker process
per core (``workers``), no dashboard; with ``scheduler="tcp://HOST:8786"`` the study runs on
that cluster unchanged (its workers need ``afc-bench[study]`` installed, the same version).
"""

from __future__ import annotations

import math
import os
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TextIO

from study.run import columns, run_batch, simulated_s_per_sample
from study.spec import Study
from study.store import ResultStore

__all__ = ["Progress", "StudyRun", "dask_client", "run_study"]


@dataclass
class StudyRun:
    """What :func:`run_study` did."""

    total: int
    already_done: int
    ran: int
    failed: int
    wall_s: float
    simulated_s: float
    workers: int

    @property
    def samples_per_s(self) -> float:
        return self.ran / self.wall_s if self.wall_s > 0 else math.nan


class Progress:
    """Samples done, rate and time left, on one line (rewritten on a terminal)."""

    def __init__(self, total: int, done: int, stream: TextIO | None = None, every_s: float = 2.0):
        self.total = total
        self.start_done = done
        self.done = done
        self.failed = 0
        self.stream = sys.stderr if stream is None else stream
        self.every_s = every_s
        self.started = time.monotonic()
        self._last = -math.inf
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, finished: int, failed: int) -> None:
        self.done += finished
        self.failed += failed
        now = time.monotonic()
        if now - self._last >= self.every_s or self.done >= self.total:
            self._last = now
            self.stream.write(
                self.line() + ("\r" if self._tty and self.done < self.total else "\n")
            )
            self.stream.flush()

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        ran = self.done - self.start_done
        rate = ran / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        left_text = "?" if not math.isfinite(left) else _duration(left)
        return (
            f"study: {self.done}/{self.total} samples ({100.0 * self.done / self.total:.1f} %), "
            f"{self.failed} failed, {rate:.2f} samples/s, {left_text} left"
        )


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


@contextmanager
def dask_client(
    scheduler: str | None = None, workers: int | None = None, *, processes: bool = True
) -> Iterator[Any]:
    """A ``distributed.Client`` on ``scheduler``, or on a new LocalCluster (closed after) of
    ``workers`` single-threaded workers (default one per core): worker processes, or threads
    of this process with ``processes=False`` (tests)."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler, timeout="30s")
        try:
            yield client
        finally:
            client.close()
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=processes,
        dashboard_address=None,
        silence_logs=40,
    )
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _failed_rows(study: Study, batch: list[int], error: BaseException) -> list[dict[str, Any]]:
    detail = "".join(traceback.format_exception_only(error)).strip()
    rows = []
    blank = {"int": 0, "float": math.nan, "bool": False, "str": ""}
    for index in batch:
        row = {name: blank[kind] for name, kind in columns(study)}
        row.update(sample=index, status="failed", error=f"task: {detail}", passed=False)
        try:
            values = study.sample_values(index)
            row["seed"] = values["seed"]
            for d in study.distributions:
                row[f"param:{d.key}"] = values[d.key]
        except Exception:  # the error above is the one to report
            pass
        rows.append(row)
    return rows


def run_study(
    study: Study,
    store: ResultStore,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    retry_failed: bool = False,
    progress_stream: TextIO | None = None,
    on_batch: Callable[[list[dict[str, Any]]], None] | None = None,
    client: Any = None,
) -> StudyRun:
    """Run every sample not yet in ``store``; rows are written as batches finish.

    ``client``: an existing ``distributed.Client`` to use (else one is made from ``scheduler``
    / ``workers``). ``on_batch(rows)`` is called after each batch is written (tests).
    """
    done = store.done(retry_failed=retry_failed)
    todo = [i for i in range(study.samples) if i not in done]
    batches = [todo[k : k + study.batch_size] for k in range(0, len(todo), study.batch_size)]
    progress = Progress(study.samples, study.samples - len(todo), progress_stream)
    started = time.monotonic()
    failed = 0
    ran = 0
    n_workers = 0
    if batches:
        with _given(client) if client is not None else dask_client(scheduler, workers) as c:
            from distributed import as_completed

            n_workers = len(c.scheduler_info(n_workers=-1).get("workers", {}))
            run_id = uuid.uuid4().hex[:8]  # keys of this run only (a resumed run reuses none)
            study_future = c.scatter(study, broadcast=True, hash=False)
            futures: dict[Any, list[int]] = {}
            for batch in batches:
                future = c.submit(
                    run_batch,
                    study_future,
                    batch,
                    key=f"study-{study.name}-{run_id}-{batch[0]}",
                    pure=False,
                )
                futures[future] = batch
            try:
                for future, result in as_completed(
                    list(futures), with_results=True, raise_errors=False
                ):
                    batch = futures[future]
                    if isinstance(result, BaseException):
                        rows = _failed_rows(study, batch, result)
                    else:
                        rows = result
                    store.write(rows)
                    bad = sum(1 for row in rows if row["status"] != "ok")
                    failed += bad
                    ran += len(rows)
                    progress.update(len(rows), bad)
                    if on_batch is not None:
                        on_batch(rows)
            finally:
                for future in futures:
                    future.cancel()
    wall = time.monotonic() - started
    return StudyRun(
        total=study.samples,
        already_done=study.samples - len(todo),
        ran=ran,
        failed=failed,
        wall_s=wall,
        simulated_s=ran * simulated_s_per_sample(study),
        workers=n_workers,
    )


@contextmanager
def _given(client: Any) -> Iterator[Any]:
    yield client
