"""``bench``: the headless command line of the bench (and, with no command, the terminal UI).

Exit codes (``bench.errors.ExitCode``): 0 ok, 1 a test failed (its limits, or the OBC faulted
during it), 2 usage or input error, 3 link error, 130 interrupted (the fin brought to rest and
disarmed). Errors name what was wrong, without a traceback.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

import protocol as p
from bench import __version__
from bench.campaign import (
    Campaign,
    CampaignAborted,
    TestSpec,
    apply_gains,
    campaign_duration_s,
    load_campaign,
    parse_test,
    results_document,
    run_campaign,
    validate_gains,
)
from bench.canport import CanSpec, CanSpecError, parse_can_spec
from bench.errors import BenchError, ExitCode, LinkError, RecordingError
from bench.experiments import parse_amplitudes, write_frequency_response_csv
from bench.export import EXPORT_FORMATS
from bench.junit import write_junit
from bench.link import DEFAULT_BAUD
from bench.results import ResultsDocument, TestResult
from bench.runner import BenchSession, SessionOptions
from bench.setpoints import Waveform, parse_waveform
from bench.telemetry import TelemetryArrays

EXIT_OK, EXIT_TEST_FAILED = ExitCode.OK, ExitCode.TEST_FAILED  # the commands' normal ends
RECORD_SILENCE_LIMIT_S = 30.0  # `bench record` gives up on an OBC silent this long (default)
INTERRUPT_OUTCOME: dict[str, str] = {}  # filled by the session as it closes (see _on_close)

console = Console(stderr=True, soft_wrap=True)  # never break an error message mid-path
out = Console(soft_wrap=True)


# ---------------------------------------------------------------------------- arguments


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _directory(text: str) -> Path:
    """An output directory: not empty, not an existing file."""
    if not text.strip():
        raise argparse.ArgumentTypeError("give a directory (an empty path would write here)")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, not a directory")
    return path


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text}")
        return value

    parse.__name__ = f"integer >= {low}"  # argparse names the type in its errors
    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)


def _can_spec(text: str) -> CanSpec:
    try:
        return parse_can_spec(text)
    except CanSpecError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _add_link_options(parser: argparse.ArgumentParser, *, top: bool = False) -> None:
    """The link, emulator and output options. They may be given before the command too
    (``bench --port X sweep ...``): the defaults live on the top-level parser only
    (``top``); a command's copy defaults to SUPPRESS, so it overrides what was given before
    the command only when given itself (argparse would otherwise write the command's
    defaults over it). ``_check_link_options`` refuses the pairs that exclude each other
    across the two levels."""

    def default(value: Any) -> Any:
        return value if top else argparse.SUPPRESS

    group = parser.add_argument_group("link")
    where = group.add_mutually_exclusive_group()
    where.add_argument(
        "--port",
        default=default(None),
        help="serial device or pyserial URL (socket://host:port, rfc2217://...); "
        "default: start the embedded emulated OBC",
    )
    where.add_argument(
        "--can",
        type=_can_spec,
        default=default(None),
        metavar="INTERFACE:CHANNEL[@BITRATE]",
        help="the OBC on a CAN bus through any python-can interface (SPEC 11), e.g. "
        "socketcan:can0, slcan:/dev/ttyACM0@1000000, pcan:PCAN_USBBUS1@500k; without "
        "@BITRATE the interface keeps its own and the budget assumes 1 Mbit/s",
    )
    group.add_argument(
        "--baud",
        type=int,
        default=default(DEFAULT_BAUD),
        help=f"baud rate (default {DEFAULT_BAUD})",
    )
    clock = group.add_mutually_exclusive_group()
    clock.add_argument(
        "--speed",
        type=_positive,
        default=default(None),
        help="embedded emulator: run X times real time (default 1)",
    )
    clock.add_argument(
        "--lockstep",
        action="store_true",
        default=default(False),
        help="embedded emulator: advance only as the setpoints allow (fast, deterministic)",
    )
    group.add_argument(
        "--seed", type=int, default=default(None), help="embedded emulator: sensor-noise seed"
    )
    group.add_argument(
        "--emulator-params",
        type=Path,
        default=default(None),
        metavar="TOML",
        help="embedded emulator: model parameter file",
    )
    parser.add_argument(
        "--out",
        type=_directory,
        default=default(Path("out")),
        metavar="DIR",
        help="output directory (default ./out)",
    )
    parser.add_argument("--note", default=default(""), help="operator note stored in the session")


def _check_link_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The exclusive pairs of ``_add_link_options`` checked across the two levels (one before
    the command, one after it; argparse checks each level alone), and ``--speed`` resolved."""
    if getattr(args, "port", None) is not None and getattr(args, "can", None) is not None:
        parser.error("argument --can: not allowed with argument --port")
    if getattr(args, "lockstep", False) and getattr(args, "speed", None) is not None:
        parser.error("argument --lockstep: not allowed with argument --speed")
    if hasattr(args, "speed") and args.speed is None:
        args.speed = 1.0


def _add_controller_options(parser: argparse.ArgumentParser, *, defaults: bool) -> None:
    group = parser.add_argument_group("controller")
    group.add_argument("--controller", choices=("pid", "mpid"), default="pid" if defaults else None)
    group.add_argument("--kp", type=float, help="Kp, V/deg (paper: 1.5)")
    group.add_argument("--ki", type=float, help="Ki, V/(deg s) (paper: 0.1)")
    group.add_argument("--kd", type=float, help="Kd, V s/deg (paper: 0.1)")
    group.add_argument("--feedback", choices=("encoder", "pot"))
    group.add_argument("--output-limit-v", type=float, help="controller output limit, V (2.5)")
    group.add_argument(
        "--profile",
        choices=("standard", "full-rate"),
        help="telemetry: standard (500 Hz) or full-rate (the 2 kHz samples, 4 per frame)",
    )


def _report_file(text: str) -> Path:
    """A file to write after the test (a JUnit report), checked before it: not a directory,
    in a directory that exists."""
    path = Path(text)
    if not text.strip():
        raise argparse.ArgumentTypeError("empty path")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory: give a file path")
    parent = path.parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text}: directory {parent} is not writable")
    return path


def _add_junit_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--junit",
        type=_report_file,
        metavar="FILE",
        help="also write the limit checks as JUnit XML (one test case per check)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bench",
        description="Aerofin actuator test bench. With no command: the terminal UI on the OBC "
        "(the embedded emulator unless --port is given).",
    )
    parser.add_argument("--version", action="version", version=f"afc-bench {__version__}")
    _add_link_options(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    sub.add_parser("ports", help="list serial ports and CAN interfaces")
    monitor = sub.add_parser("monitor", help="plain live view of the telemetry (no UI)")
    _add_link_options(monitor)
    info = sub.add_parser("info", help="summarise a session file (truncated ones too)")
    info.add_argument("session", type=Path)
    info.add_argument("--json", action="store_true", help="machine-readable output")
    recover = sub.add_parser("recover", help="rewrite a truncated session into a complete one")
    recover.add_argument("session", type=Path)
    recover.add_argument("--output", type=Path, help="default: SESSION.recovered.mcap")
    recover.add_argument(
        "--force", action="store_true", help="replace an earlier recovered copy at --output"
    )
    export = sub.add_parser(
        "export", help="export a session to CSV, MATLAB .mat, or its CAN frames to ASC or BLF"
    )
    export.add_argument("session", type=Path)
    export.add_argument("--format", choices=EXPORT_FORMATS, required=True)
    export.add_argument(
        "--out",
        type=Path,
        required=True,
        dest="export_out",
        help="directory (csv), .mat file, or .asc/.blf file (the CAN frames of a --can session)",
    )
    export.add_argument(
        "--force", action="store_true", help="replace files of an earlier export at --out"
    )

    config = sub.add_parser("config", help="read or set the OBC configuration")
    _add_link_options(config)
    _add_controller_options(config, defaults=False)

    record = sub.add_parser("record", help="free-running recording")
    _add_link_options(record)
    record.add_argument("--duration-s", type=_positive, required=True)
    record.add_argument(
        "--give-up-after-s",
        type=_positive,
        default=RECORD_SILENCE_LIMIT_S,
        help="stop (exit 3, the recording kept) when the OBC has sent nothing for this long "
        f"(default {RECORD_SILENCE_LIMIT_S:g})",
    )

    tests = []
    for name, help_text in (
        ("square", "square-wave test"),
        ("sine", "sine test"),
        ("step", "step test"),
    ):
        test = sub.add_parser(name, help=help_text)
        tests.append(test)
        _add_link_options(test)
        _add_controller_options(test, defaults=True)
        test.add_argument("--amplitude-deg", type=float, required=True)
        test.add_argument("--offset-deg", type=float, default=0.0)
        if name == "step":
            test.add_argument("--hold-s", type=_positive, default=1.0)
            test.add_argument("--delay-s", type=float, default=0.2)
        else:
            test.add_argument("--freq-hz", type=_positive, required=True)
            test.add_argument("--cycles", type=_positive_int, default=2)
    sweep = sub.add_parser("sweep", help="closed-loop frequency response (the paper's sweep)")
    _add_link_options(sweep)
    _add_controller_options(sweep, defaults=True)
    sweep.add_argument("--freqs", default="0.1:3.0:0.1", help="START:STOP:STEP or a comma list, Hz")
    sweep.add_argument("--amplitude-deg", type=float, default=10.0)
    sweep.add_argument(
        "--amplitudes",
        metavar="DEG,DEG,...",
        help="an amplitude map: the sweep at each amplitude (deg, e.g. 1,2,5,10), instead of "
        "--amplitude-deg; the report draws the response against frequency and amplitude",
    )
    sweep.add_argument(
        "--cycles", type=_positive_int, default=2, help="measured cycles per frequency"
    )
    sweep.add_argument(
        "--settle-cycles", type=_non_negative_int, default=1, help="cycles discarded per frequency"
    )
    sweep.add_argument("--compare", action="store_true", help="run both pid and mpid")
    sweep.add_argument(
        "--method",
        choices=("stepped", "chirp", "multisine"),
        default="stepped",
        help="stepped: one sine per frequency (the paper's, default); chirp (periodic, "
        "logarithmic) or multisine (Schroeder phases, the chirp's spectrum, --amplitude-deg "
        "its level: the sine of the same mean square, the peak about 1.4 times it): one "
        "broadband record, H1 = Sxy/Sxx with the coherence of every line (--cycles and "
        "--settle-cycles are the stepped sine's)",
    )
    for test_parser in (*tests, sweep):
        _add_junit_option(test_parser)

    run = sub.add_parser("run", help="run a campaign file (TOML)")
    _add_link_options(run)
    run.add_argument("campaign", type=Path)
    _add_junit_option(run)

    report = sub.add_parser("report", help="figures and an HTML report from a results directory")
    report.add_argument("source", type=Path, help="results directory or session .mcap")
    report.add_argument("--out", type=Path, dest="report_out", help="default: SOURCE/report")
    report.add_argument(
        "--against",
        type=Path,
        metavar="DIR",
        help="a second results directory (e.g. the same sweep of the emulator fitted to this "
        "bench, sim-obc fit): the Bode difference of the sweeps they share",
    )
    return parser


# ---------------------------------------------------------------------------- helpers


def _remember_close(report: str) -> None:
    INTERRUPT_OUTCOME["text"] = report


def open_session(args: argparse.Namespace, *, record: bool = True) -> BenchSession:
    return BenchSession(session_options(args, record=record), _event_printer, _remember_close)


def session_options(args: argparse.Namespace, *, record: bool = True) -> SessionOptions:
    can: CanSpec | None = getattr(args, "can", None)
    return SessionOptions(
        port=can.port if can is not None else args.port,
        baud=args.baud,
        speed=args.speed,
        lockstep=args.lockstep,
        seed=args.seed,
        emulator_params=args.emulator_params,
        out_dir=args.out,
        record=record,
        note=args.note,
    )


def config_from_args(base: p.Config, args: argparse.Namespace) -> p.Config:
    """``base`` with the controller options of the command line (checked first)."""
    return apply_gains(base, validate_gains(vars(args)), getattr(args, "controller", None))


def format_config(report: p.ConfigReport) -> Table:
    table = Table(title=f"OBC configuration (hash {report.config_hash:08x})", show_header=False)
    table.add_row("controller", p.ControllerKind(report.controller).name.lower())
    table.add_row("feedback", p.FeedbackSource(report.feedback).name.lower())
    table.add_row("telemetry profile", p.TelemetryProfile(report.telemetry_profile).name.lower())
    table.add_row("Kp", f"{report.kp_v_per_deg:g} V/deg")
    table.add_row("Ki", f"{report.ki_v_per_deg_s:g} V/(deg s)")
    table.add_row("Kd", f"{report.kd_v_s_per_deg:g} V s/deg")
    table.add_row("output limit", f"{report.output_limit_v:g} V")
    table.add_row("fin limit", f"{report.fin_limit_deg:g} deg")
    table.add_row("watchdog", f"{report.watchdog_ms} ms")
    table.add_row("sensor disagreement limit", f"{report.disagreement_limit_deg:g} deg")
    return table


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TextColumn("{task.fields[detail]}"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


@contextmanager
def progress_bar(description: str) -> Iterator[Callable[[float], None]]:
    """One bar: ``update(fraction)``."""
    with _progress() as bar:
        task = bar.add_task(escape(description), total=1.0, detail="")
        yield lambda fraction: bar.update(task, completed=fraction)


@contextmanager
def progress_per_test() -> Iterator[Callable[[str, float, str], None]]:
    """A bar per test: ``update(test_label, fraction, detail)``."""
    with _progress() as bar:
        tasks: dict[str, Any] = {}

        def update(label: str, fraction: float, detail: str) -> None:
            if label not in tasks:
                tasks[label] = bar.add_task(escape(label), total=1.0, detail="")
            bar.update(tasks[label], completed=fraction, detail=escape(detail))

        yield update


def _event_printer(kind: str, text: str) -> None:
    console.print(Text.assemble((kind, "yellow"), ": ", text))


def waveform_from_args(args: argparse.Namespace) -> Waveform:
    if args.command == "step":
        return parse_waveform(
            "step",
            amplitude_deg=args.amplitude_deg,
            offset_deg=args.offset_deg,
            hold_s=args.hold_s,
            delay_s=args.delay_s,
        )
    return parse_waveform(
        args.command,
        amplitude_deg=args.amplitude_deg,
        offset_deg=args.offset_deg,
        freq_hz=args.freq_hz,
        cycles=args.cycles,
    )


# ---------------------------------------------------------------------------- commands


def cmd_ports(args: argparse.Namespace) -> int:
    """The serial ports (``--port``) and the CAN interfaces python-can detects (``--can``)."""
    from bench.canport import detect_can_interfaces
    from bench.serialports import serial_ports

    ports = serial_ports()
    if ports:
        table = Table("--port", "device now", "description", "hardware id", title="serial ports")
        for port in ports:
            table.add_row(
                escape(port.path), escape(port.device), escape(port.description), escape(port.hwid)
            )
        out.print(table)
        if any(port.stable_path for port in ports):
            out.print(
                "A /dev/serial/by-id path follows its adapter to whatever device it gets when "
                "it is unplugged and plugged in again: the bench reconnects to the path it was "
                "given."
            )
    else:
        out.print("no serial ports found (the embedded emulator needs none: run `bench`)")
    configs = detect_can_interfaces()
    if configs:
        table = Table("--can", "details", title="CAN interfaces (python-can)")
        for config in configs:
            spec = f"{config.get('interface')}:{config.get('channel')}"
            details = ", ".join(
                f"{key}={value}"
                for key, value in config.items()
                if key not in ("interface", "channel")
            )
            if config.get("interface") == "virtual":
                details = (details + ", " if details else "") + "in-process only"
            table.add_row(escape(spec), escape(details))
        out.print(table)
    else:
        out.print(
            "no CAN interfaces detected by python-can (an slcan adapter is a serial port "
            "above: --can slcan:DEVICE@BITRATE)"
        )
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    from bench.sessionfile.reader import session_info

    info = session_info(args.session)
    if args.json:
        out.print_json(json.dumps(info, default=str))
    else:
        out.print(json.dumps(info, indent=2, default=str), markup=False, highlight=False)
    return EXIT_OK


def cmd_recover(args: argparse.Namespace) -> int:
    from bench.sessionfile.recover import recover_session

    report = recover_session(args.session, args.output, overwrite=args.force)
    state = "complete" if report.source_complete else f"damaged: {report.damage}"
    out.print(f"{report.source}: {state}", markup=False)
    out.print(
        f"recovered {report.messages} messages ({report.span_s:.1f} s of OBC time, "
        f"{report.bytes_out} bytes) into {report.output}",
        markup=False,
    )
    for topic, count in sorted(report.topic_counts.items()):
        out.print(f"  {topic}: {count}", markup=False)
    return EXIT_OK


def cmd_export(args: argparse.Namespace) -> int:
    from bench.export import export_session

    def warn(damage: str) -> None:
        console.print(
            Text.assemble(
                ("warning", "yellow"),
                f": {args.session} is damaged ({damage}); the export holds what could be read",
            )
        )

    paths = export_session(
        args.session, args.format, args.export_out, overwrite=args.force, on_damage=warn
    )
    for path in paths:
        out.print(str(path), markup=False)
    return EXIT_OK


def cmd_config(args: argparse.Namespace) -> int:
    with open_session(args, record=False) as session:
        link = session.link
        assert link is not None and link.config_report is not None
        report = link.config_report
        new = config_from_args(report.config(), args)
        if new != report.config():
            report = link.configure(new)
        out.print(format_config(report))
    return EXIT_OK


def cmd_record(args: argparse.Namespace) -> int:
    """Free-running recording of ``--duration-s`` of OBC time (summed across OBC restarts); a
    lockstep emulator runs as fast as it can. Gives up when the OBC has been silent (link down
    or no telemetry) for ``--give-up-after-s``."""
    silence_limit_s = args.give_up_after_s
    with open_session(args) as session:
        link = session.link
        assert link is not None
        link.set_free_run("fast")
        ticks_wanted = round(args.duration_s * link.ident.tick_rate_hz)
        start = link.obc_ticks_elapsed
        last_progress, silent_since = start, time.monotonic()
        with progress_bar(f"recording {args.duration_s:g} s") as progress:
            while (recorded := link.obc_ticks_elapsed - start) < ticks_wanted:
                session.client.check_alive()
                if link.recording_error:  # a full disk: what is on it so far is kept
                    raise RecordingError(
                        f"writing the session failed ({link.recording_error}), noticed "
                        f"{recorded / link.ident.tick_rate_hz:.1f} s of OBC time into the "
                        "recording; the file keeps what was written before the failure "
                        "(`bench info` gives how much)"
                    )
                progress(min(recorded / ticks_wanted, 1.0))
                now = time.monotonic()
                if recorded != last_progress:
                    last_progress, silent_since = recorded, now
                elif now - silent_since > silence_limit_s:
                    state = "the link is down" if not link.connected else "no telemetry"
                    raise LinkError(
                        f"{state} for {silence_limit_s:g} s: the OBC is gone; "
                        f"{recorded / link.ident.tick_rate_hz:.1f} s of OBC time recorded to "
                        f"{session.session_path}"
                    )
                time.sleep(0.05)
            progress(1.0)
        out.print(
            f"recorded {args.duration_s:g} s of OBC time to {session.session_path}", markup=False
        )
    return EXIT_OK


def _cli_test_spec(args: argparse.Namespace) -> TestSpec:
    """The one test a `bench square|sine|step|sweep` command line describes."""
    raw: dict[str, Any] = {"name": args.command, "kind": args.command}
    if args.command == "sweep":
        raw.update(
            freqs=args.freqs,
            amplitude_deg=args.amplitude_deg,
            cycles=args.cycles,
            settle_cycles=args.settle_cycles,
            method=args.method,
        )
        if args.amplitudes is not None:
            raw["amplitudes_deg"] = parse_amplitudes(args.amplitudes)
        raw["controllers"] = ["pid", "mpid"] if args.compare else [args.controller]
    else:
        waveform = waveform_from_args(args)
        raw.update(waveform.to_dict())
        raw["kind"] = args.command
        raw["controller"] = args.controller
    for key in ("kp", "ki", "kd", "feedback", "output_limit_v", "profile"):
        if getattr(args, key, None) is not None:
            raw[key] = getattr(args, key)
    return parse_test(raw)


def run_and_write(
    args: argparse.Namespace, campaign: Campaign
) -> tuple[ResultsDocument, list[dict[str, Any]]]:
    """Run a campaign in one session; write results.json (and frequency_response.csv, and the
    JUnit XML if asked)."""
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    options = session_options(args)
    options.campaign = f"{campaign.name} ({campaign.path})"
    total_s = campaign_duration_s(campaign)
    aborted: CampaignAborted | None = None
    with BenchSession(options, _event_printer, _remember_close) as session:
        console.print(
            f"{campaign.name}: {len(campaign.tests)} test(s), {total_s:.0f} s of OBC time",
            markup=False,
        )

        def so_far(entries: list[TestResult], *, sweep_running: bool = False) -> None:
            """What was measured, should the campaign not finish: after each test, and (with
            ``sweep_running``) after each frequency of a sweep, its entry so far the last."""
            unfinished = (
                f"interrupted during {entries[-1].name}: {entries[-1].error}"
                if sweep_running
                else f"interrupted after {len(entries)} of the campaign's tests"
            )
            results_document(session, campaign, entries, aborted=unfinished).write(
                args.out / "results.json"
            )

        with progress_per_test() as progress:
            try:
                entries = run_campaign(
                    session,
                    campaign,
                    progress=progress,
                    sweep_rows=rows,
                    on_entry=so_far,
                    on_partial=functools.partial(so_far, sweep_running=True),
                )
            except CampaignAborted as error:  # keep what was measured before the link failed
                aborted, entries = error, error.entries
        results = results_document(
            session, campaign, entries, aborted=str(aborted) if aborted else None
        )
    results.write(args.out / "results.json")
    if getattr(args, "junit", None):
        write_junit(results, args.junit)
    if rows:
        write_frequency_response_csv(args.out / "frequency_response.csv", rows)
    if aborted is not None:
        raise aborted
    return results, rows


def _print_outcome(results: ResultsDocument, out_dir: Path) -> int:
    table = Table("test", "controller", "result", "limits")
    for entry in results.tests:
        amplitude_map = entry.amplitude_map
        controllers = entry.controllers or (
            amplitude_map.sweeps[0].controllers if amplitude_map and amplitude_map.sweeps else {}
        )
        controller = entry.controller or ", ".join(controllers)
        failed = [item.limit for item in entry.limits if not item.passed]
        faults = [f"{f.code} at tick {f.tick}" for f in entry.run.faults] if entry.run else []
        verdict = "[green]pass[/]" if entry.passed else "[red]FAIL[/]"
        detail = "; ".join(failed) + (f" faults: {', '.join(faults)}" if faults else "")
        if entry.error:
            detail = f"{entry.error} {detail}".strip()
        table.add_row(
            escape(entry.name), controller, verdict, escape(detail) or f"{len(entry.limits)} ok"
        )
    out.print(table)
    out.print(f"wrote {out_dir / 'results.json'} and {out_dir / 'session.mcap'}", markup=False)
    return EXIT_OK if results.passed else EXIT_TEST_FAILED


def cmd_test(args: argparse.Namespace) -> int:
    spec = _cli_test_spec(args)
    campaign = Campaign(args.command, "command line", Path("<command line>"), (spec,))
    results, _rows = run_and_write(args, campaign)
    return _print_outcome(results, args.out)


def cmd_run(args: argparse.Namespace) -> int:
    campaign = load_campaign(args.campaign)
    results, _rows = run_and_write(args, campaign)
    return _print_outcome(results, args.out)


def cmd_report(args: argparse.Namespace) -> int:
    from bench.report import build_report

    source: Path = args.source
    default_out = (source if source.is_dir() else source.parent) / "report"
    result = build_report(source, args.report_out or default_out, against=args.against)
    out.print(f"wrote {result.html}", markup=False)
    return EXIT_OK


def cmd_tui(args: argparse.Namespace) -> int:
    """The terminal UI (the default command). Each UI session records into its own
    timestamped directory under --out, so that starting it again never meets an old file."""
    from bench.tui import run_tui

    options = session_options(args)
    options.out_dir = args.out / time.strftime("bench-%Y%m%d-%H%M%S")
    return run_tui(options)


def cmd_monitor(args: argparse.Namespace) -> int:
    """Plain live view of the telemetry until Ctrl-C, for a terminal without the UI."""
    from bench.engine.ring import TelemetryRing

    with open_session(args, record=False) as session:
        link = session.link
        assert link is not None
        link.set_free_run("paced")
        scaling = session.scaling
        console.print("monitoring the OBC; Ctrl-C to stop")
        cursor = 0
        with Live(console=out, refresh_per_second=10) as live:
            while True:
                time.sleep(0.1)
                session.client.check_alive()
                cursor, rows = link.telemetry_since(cursor)
                if len(rows):
                    latest = TelemetryRing.columns(rows[-1:])
                    live.update(_monitor_table(link, latest, scaling))


def _monitor_table(link: Any, row: dict[str, Any], scaling: Any) -> Table:
    tel = TelemetryArrays.from_raw(row, scaling)
    ident = link.ident
    table = Table(
        title=f"{ident.firmware_name} {ident.firmware_version} on {link.port}", show_header=False
    )
    tick = int(tel.tick[0])
    table.add_row("OBC time", f"{tel.t_s[0]:10.3f} s (tick {tick})")
    table.add_row("state", p.enum_name(p.ObcState, int(tel.state[0])))
    table.add_row("reference", f"{tel.ref_deg[0]:8.3f} deg")
    table.add_row("fin (pot)", f"{tel.pot_deg[0]:8.3f} deg")
    count = int(tel.encoder_count[0])
    table.add_row("fin (encoder side)", f"{tel.encoder_fin_deg[0]:8.3f} deg  ({count} counts)")
    table.add_row("load", f"{tel.load_nm[0]:8.2f} N m")
    table.add_row("controller output", f"{tel.u_v[0]:8.3f} V")
    table.add_row("current", f"{tel.current_a[0]:8.3f} A")
    flags = int(tel.flags[0])
    names = [flag.name.lower() for flag in p.TelemetryFlag if flags & flag and flag.name]
    table.add_row("flags", ", ".join(names) or "-")
    health = link.health.last
    if health:
        table.add_row(
            "link rx",
            f"{health.get('rx_frames_per_s') or 0:6.0f} frames/s, "
            f"{health.get('rx_crc_failures', 0)} CRC failures, "
            f"{health.get('rx_frames_lost', 0)} frames lost",
        )
    return table


COMMANDS: dict[str | None, Callable[[argparse.Namespace], int]] = {
    None: cmd_tui,
    "monitor": cmd_monitor,
    "ports": cmd_ports,
    "info": cmd_info,
    "recover": cmd_recover,
    "export": cmd_export,
    "config": cmd_config,
    "record": cmd_record,
    "square": cmd_test,
    "sine": cmd_test,
    "step": cmd_test,
    "sweep": cmd_test,
    "run": cmd_run,
    "report": cmd_report,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_link_options(parser, args)
    # SIGTERM (a CI job cancelled) takes the same safe path as Ctrl-C
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        report = INTERRUPT_OUTCOME.get("text", "stopped")
        return _failed("interrupted", report, ExitCode.INTERRUPTED, "yellow")
    except BenchError as error:  # each error knows its exit code and label
        return _failed(error.label, str(error), error.exit_code)
    except (ValueError, OSError) as error:  # bad input files, protocol.LinkBudgetError
        return _failed("error", str(error), ExitCode.USAGE)


def _failed(label: str, message: str, code: int, style: str = "red") -> int:
    """Print ``label: message`` to stderr (the message literally: paths and values may hold
    square brackets) and return the exit code."""
    console.print(Text.assemble((label, style), ": ", message))
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
