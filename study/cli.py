"""``sim-obc study STUDY.toml``: a tolerance study on Dask, and its answer.

    sim-obc study STUDY.toml [--out DIR] [--format parquet|csv]
                             [--scheduler tcp://HOST:8786 | --workers N] [--retry-failed]
    sim-obc study STUDY.toml --answer-only [--out DIR]

Runs every sample of the study (``study/spec.py`` describes the file) not yet in ``DIR``
(default ``out/study-NAME``), writing its row as its batch finishes, then writes the answer:
``DIR/answer.json``, ``DIR/report/index.html`` and ``DIR/worst/``. Run the same command again
after an interruption to resume. Exit codes: 0 done, 1 some samples failed (their errors are
in their rows), 2 a usage or study-file error, 3 the cluster could not be reached,
130 interrupted (the rows so far are kept).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sim-obc study",
        description="Tolerance study: parameter distributions, campaign tests on every sample "
        "(batched emulator, the bench's analysis and limits), on Dask.",
    )
    parser.add_argument("study", type=Path, help="study file (TOML)")
    parser.add_argument("--out", type=Path, help="results directory (default out/study-NAME)")
    parser.add_argument(
        "--format", choices=("parquet", "csv"), default="parquet", help="row format"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:8786", help="run on this Dask cluster's scheduler"
    )
    where.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="LocalCluster worker processes (default: one per core)",
    )
    parser.add_argument(
        "--retry-failed", action="store_true", help="run again the samples recorded as failed"
    )
    parser.add_argument(
        "--answer-only",
        action="store_true",
        help="run nothing: write the answer and report from the rows in --out",
    )
    return parser


def _error(message: str, code: int = 2) -> int:
    print(f"sim-obc study: error: {message}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        return _error(f"--workers must be >= 1, got {args.workers}")
    from study.spec import StudyError, load_study
    from study.store import ResultStore

    try:
        study = load_study(args.study)
        out = args.out if args.out is not None else Path("out") / f"study-{study.name}"
        store = ResultStore(out, study, args.format)
    except StudyError as error:
        return _error(str(error))
    except OSError as error:
        return _error(f"cannot use the results directory: {error}")
    from study.answer import summary_lines, write_answer
    from study.run import simulated_s_per_sample

    if not args.answer_only:
        from study.distributed import run_study

        where = args.scheduler or f"a LocalCluster of {args.workers or 'one worker per core'}"
        print(
            f"study {study.name}: {study.samples} samples x {simulated_s_per_sample(study):g} "
            f"simulated s, on {where}; rows in {store.path}",
            file=sys.stderr,
        )
        try:
            run = run_study(
                study,
                store,
                scheduler=args.scheduler,
                workers=args.workers,
                retry_failed=args.retry_failed,
            )
        except KeyboardInterrupt:
            saved = len(store.done())
            print(
                f"\nsim-obc study: interrupted: {saved} of {study.samples} samples are saved in "
                f"{out}; run the same command again to resume",
                file=sys.stderr,
            )
            return 130
        except StudyError as error:  # the results directory turned out unreadable
            return _error(str(error))
        except OSError as error:  # the scheduler could not be reached
            return _error(f"cluster: {error}", 3)
        if run.ran:
            print(
                f"ran {run.ran} samples ({run.already_done} were done) on {run.workers} "
                f"worker(s) in {run.wall_s:.1f} s: {run.simulated_s / run.wall_s:.0f} simulated "
                "s per wall s",
                file=sys.stderr,
            )
    try:
        answer, report = write_answer(study, store)
    except StudyError as error:
        return _error(str(error))
    for line in summary_lines(answer):
        print(line)
    print(f"answer: {out / 'answer.json'}; report: {report}; worst samples: {out / 'worst'}")
    return 1 if answer.samples_failed else 0


if __name__ == "__main__":
    sys.exit(main())
