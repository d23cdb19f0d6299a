"""``sim-obc``: the emulated OBC.

    sim-obc --pty [--link PATH] [--speed X | --lockstep] [--seed N] [--params FILE] ...
    sim-obc --can-slcan-pty [--link PATH] [--can-bitrate BIT_S] ...   (the CAN mapping, slcan)
    sim-obc simulate --waveform square --amplitude-deg 10 --freq-hz 0.5 --duration-s 4 ...
    sim-obc study STUDY.toml [--out DIR] [--scheduler tcp://HOST:8786]   (the study package)
    sim-obc fit SESSION_EXPORT_DIR --params BASE.toml --out FITTED.toml

With ``--pty`` or ``--can-slcan-pty`` the first line on stdout is the device path to open.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import protocol as p
from protocol import can
from sim_obc.firmware import Firmware, ObcConstants
from sim_obc.fit import add_fit_parser, run_fit
from sim_obc.loop import ActuatorLoop
from sim_obc.params import Params, ParamsError, load_params
from sim_obc.serve import (
    RECONNECT_PAUSE_S,
    FaultInjection,
    LineFaults,
    PtyTransport,
    TcpTransport,
    announce_stdout,
    serve,
)
from sim_obc.simulate import add_simulate_parser, run_simulate
from sim_obc.slcan import SlcanPtyTransport

EXIT_USAGE = 2

#: Entry-point group of commands other packages add to ``sim-obc`` (``sim-obc study`` is the
#: ``study`` package's). The emulator never imports them: a command is looked up by name and
#: loaded only when it is the one asked for.
COMMAND_GROUP = "sim_obc.commands"


def plugin_command(name: str) -> EntryPoint | None:
    """The installed ``sim-obc NAME`` command of another package, if there is one."""
    for entry in entry_points(group=COMMAND_GROUP):
        if entry.name == name:
            return entry
    return None


def _plugin_epilog() -> str | None:
    """The other packages' installed commands, for --help (argparse does not know them)."""
    names = sorted({entry.name for entry in entry_points(group=COMMAND_GROUP)})
    if not names:
        return None
    listed = ", ".join(f"sim-obc {name}" for name in names)
    return f"Also installed: {listed} (each with its own --help)."


def obc_constants(params: Params, *, lockstep: bool, watchdog_ms: int) -> ObcConstants:
    """The firmware's published constants and default configuration, from the parameters."""
    mech, sensors, ctl = params.mechanics, params.sensors, params.controller
    default_config = p.Config(
        controller=p.ControllerKind.MPID if ctl.kind == "mpid" else p.ControllerKind.PID,
        feedback=p.FeedbackSource.POT if ctl.feedback == "pot" else p.FeedbackSource.ENCODER,
        telemetry_profile=p.TelemetryProfile.STANDARD,
        kp_v_per_deg=ctl.kp_v_per_deg,
        ki_v_per_deg_s=ctl.ki_v_per_deg_s,
        kd_v_s_per_deg=ctl.kd_v_s_per_deg,
        output_limit_v=ctl.output_limit_v,
        fin_limit_mdeg=round(min(mech.delta_max_deg, p.FIN_LIMIT_DEG) * 1000),
        watchdog_ms=watchdog_ms,
    )
    return ObcConstants(
        tick_rate_hz=round(params.firmware.control_rate_hz),
        telemetry_rate_hz=round(params.firmware.telemetry_rate_hz),
        encoder_counts_per_rev=sensors.encoder_counts_per_rev,
        gear_ratio=mech.gear_ratio_n0,
        gear_model=p.GearModel.COS if mech.gear_model == "cos" else p.GearModel.CONSTANT,
        pot_deg_per_lsb=sensors.pot_deg_per_lsb,
        load_nm_per_lsb=sensors.load_nm_per_lsb,
        max_current_a=params.driver.i_max_a,
        fin_limit_deg=min(mech.delta_max_deg, p.FIN_LIMIT_DEG),
        default_config=default_config,
        emulated=True,
        lockstep=lockstep,
    )


def build_firmware(
    params: Params,
    *,
    lockstep: bool = False,
    watchdog_ms: int = 100,
    protocol_minor: int | None = None,
) -> Firmware:
    return Firmware(
        obc_constants(params, lockstep=lockstep, watchdog_ms=watchdog_ms),
        ActuatorLoop(params),
        protocol_minor=protocol_minor,
    )


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sim-obc",
        description="Emulated aerofin-actuator OBC: the paper's nonlinear plant, constant-current "
        f"driver, sensors and PID/modified PID at 2 kHz, speaking protocol "
        f"{p.PROTOCOL_MAJOR}.{p.PROTOCOL_MINOR}.",
        epilog=_plugin_epilog(),
    )
    serve_opts = parser.add_argument_group("serving")
    where = serve_opts.add_mutually_exclusive_group()
    where.add_argument(
        "--pty", action="store_true", help="serve on a new pseudo-terminal (path on stdout)"
    )
    where.add_argument(
        "--tcp",
        metavar="HOST:PORT",
        help="serve on a TCP port (raw: bench --port socket://HOST:PORT); port 0 picks a free "
        "one; the URL goes to stdout",
    )
    where.add_argument(
        "--can-slcan-pty",
        action="store_true",
        help="serve the CAN mapping (SPEC 11) behind an emulated slcan USB-CAN adapter on a new "
        "pseudo-terminal (path on stdout): bench --can slcan:PATH@BITRATE",
    )
    serve_opts.add_argument(
        "--can-bitrate",
        type=int,
        default=None,
        metavar="BIT_S",
        help="with --can-slcan-pty: the bus's bit rate (default 1000000); a client that opens "
        "the adapter at another rate reaches nothing",
    )
    serve_opts.add_argument(
        "--rfc2217",
        action="store_true",
        help="with --tcp: speak RFC 2217 (bench --port rfc2217://HOST:PORT)",
    )
    serve_opts.add_argument(
        "--link", type=Path, help="also make a symlink PATH to the pty (--pty, --can-slcan-pty)"
    )
    clock = serve_opts.add_mutually_exclusive_group()
    clock.add_argument(
        "--speed", type=_positive_float, default=1.0, help="run X times real time (default 1)"
    )
    clock.add_argument(
        "--lockstep",
        action="store_true",
        help="advance only as far as the received setpoints/heartbeats allow, as fast as possible",
    )
    serve_opts.add_argument("--seed", type=int, default=None, help="sensor-noise seed")
    serve_opts.add_argument("--params", type=Path, help="TOML file overriding model parameters")
    serve_opts.add_argument(
        "--driver", choices=("averaged", "switching"), help="motor driver model"
    )
    serve_opts.add_argument(
        "--watchdog-ms", type=int, default=100, help="heartbeat watchdog, ms (0 disables)"
    )
    serve_opts.add_argument(
        "--protocol-minor",
        type=int,
        default=None,
        metavar="N",
        help=f"speak protocol {p.PROTOCOL_MAJOR}.N (default {p.PROTOCOL_MINOR}): 0 as a 1.0 OBC; "
        f"above {p.PROTOCOL_MINOR} as a newer OBC, with payload fields, a message type, a "
        "telemetry flag and a STATUS reason this protocol does not define",
    )
    serve_opts.add_argument(
        "--stdin-lifeline",
        action="store_true",
        help="exit when stdin reaches end of file (a parent that dies closes it)",
    )
    faults = parser.add_argument_group("fault injection")
    faults.add_argument(
        "--bit-error-rate",
        type=float,
        default=0.0,
        metavar="P",
        help="flip each bit the OBC sends with probability P",
    )
    faults.add_argument(
        "--rx-bit-error-rate",
        type=float,
        default=0.0,
        metavar="P",
        help="flip each bit the OBC receives with probability P",
    )
    faults.add_argument(
        "--fault-log",
        type=Path,
        metavar="FILE",
        help="at exit, write the sequence numbers of every frame corrupted or dropped (JSON)",
    )
    faults.add_argument(
        "--drop-rate",
        type=float,
        default=0.0,
        metavar="P",
        help="drop whole outgoing frames with probability P",
    )
    faults.add_argument(
        "--stall-ms",
        type=int,
        default=0,
        metavar="N",
        help="go silent once for N ms (at --stall-at-s of OBC time)",
    )
    faults.add_argument("--stall-at-s", type=float, default=1.0, metavar="S")
    faults.add_argument(
        "--disconnect-after",
        type=float,
        default=None,
        metavar="S",
        help="close the pty after S s of OBC time and reopen it (new path; --link follows)",
    )
    faults.add_argument(
        "--outage-s",
        type=float,
        default=RECONNECT_PAUSE_S,
        metavar="S",
        help=f"with --disconnect-after: reopen it S s later (default {RECONNECT_PAUSE_S:g})",
    )
    faults.add_argument(
        "--reset-after",
        type=float,
        default=None,
        metavar="S",
        help="reset the OBC after S s of OBC time (tick 0 again, disarmed, default "
        "configuration), the pty staying open: a brown-out behind a USB adapter",
    )
    faults.add_argument(
        "--faults-after-arm",
        action="store_true",
        help="--disconnect-after and --reset-after count from the first ARM, not from boot "
        "(a fault at a known moment of the first test, however long the host takes to start)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_simulate_parser(sub)
    add_fit_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and not argv[0].startswith("-"):
        command = plugin_command(argv[0])
        if command is not None:
            return int(command.load()(argv[1:]))
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "simulate":
        return run_simulate(args)
    if args.command == "fit":
        return run_fit(args)
    if not (args.pty or args.tcp or args.can_slcan_pty):
        parser.error(
            "nothing to do: give --pty, --tcp or --can-slcan-pty to serve, or a COMMAND "
            "(simulate, fit, study)"
        )
    if args.can_bitrate is not None and not args.can_slcan_pty:
        parser.error("--can-bitrate goes with --can-slcan-pty")
    if args.can_slcan_pty and (args.bit_error_rate or args.rx_bit_error_rate):
        parser.error(
            "--bit-error-rate and --rx-bit-error-rate corrupt bytes of the serial framing; on CAN "
            "a frame hit by a bit error fails its CRC-15 and the controller sends it again, so "
            "none reaches the link: use --drop-rate (whole messages lost) with --can-slcan-pty"
        )
    if args.rfc2217 and not args.tcp:
        parser.error("--rfc2217 goes with --tcp HOST:PORT")
    if args.tcp and args.link:
        parser.error("--link goes with --pty (a TCP port has a URL, not a device path)")
    overrides: dict[str, object] = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.driver is not None:
        overrides["driver.model"] = args.driver
    if not 0 <= args.watchdog_ms <= 65535:
        parser.error(f"--watchdog-ms must be within 0..65535, got {args.watchdog_ms}")
    try:
        params = load_params(args.params, overrides)
        fault_injection = FaultInjection(
            bit_error_rate=args.bit_error_rate,
            drop_rate=args.drop_rate,
            rx_bit_error_rate=args.rx_bit_error_rate,
            stall_ms=args.stall_ms,
            stall_at_s=args.stall_at_s,
            disconnect_after_s=args.disconnect_after,
            outage_s=args.outage_s,
            reset_after_s=args.reset_after,
            from_first_arm=args.faults_after_arm,
            seed=params.seed + 1,
        )
    except (ParamsError, ValueError) as error:
        print(f"sim-obc: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    if args.protocol_minor is not None and not 0 <= args.protocol_minor <= 255:
        parser.error(f"--protocol-minor must be within 0..255, got {args.protocol_minor}")

    def boot() -> Firmware:
        return build_firmware(
            params,
            lockstep=args.lockstep,
            watchdog_ms=args.watchdog_ms,
            protocol_minor=args.protocol_minor,
        )

    firmware = boot()
    transport: PtyTransport | TcpTransport | SlcanPtyTransport
    try:
        if args.can_slcan_pty:
            transport = SlcanPtyTransport(
                args.link, bus_bitrate=args.can_bitrate or can.NOMINAL_BITRATE
            )
        elif args.tcp:
            host, _, port = args.tcp.rpartition(":")
            transport = TcpTransport(host or "127.0.0.1", int(port), rfc2217=args.rfc2217)
        else:
            transport = PtyTransport(args.link)
    except ValueError as error:
        if args.can_slcan_pty:
            print(f"sim-obc: error: {error}", file=sys.stderr)
        else:
            print(f"sim-obc: error: --tcp {args.tcp!r}: expected HOST:PORT", file=sys.stderr)
        return EXIT_USAGE
    except OSError as error:
        where = f"TCP port {args.tcp}" if args.tcp else "the pty or link"
        print(f"sim-obc: error: cannot serve on {where}: {error}", file=sys.stderr)
        return EXIT_USAGE
    announce_stdout(transport.path)
    line_faults = LineFaults()
    code = serve(
        firmware,
        transport,
        speed=args.speed,
        lockstep=args.lockstep,
        faults=fault_injection,
        announce=announce_stdout,
        lifeline_fd=sys.stdin.fileno() if args.stdin_lifeline else None,
        rebuild=boot,
        fault_log=line_faults,
    )
    if fault_injection.bit_error_rate or fault_injection.rx_bit_error_rate or args.drop_rate:
        print(f"sim-obc: {line_faults.summary()}", file=sys.stderr)
    if args.fault_log is not None:
        try:
            line_faults.write(args.fault_log)
        except OSError as error:
            print(f"sim-obc: error: cannot write the fault log: {error}", file=sys.stderr)
            return code or 1
    return code


if __name__ == "__main__":
    sys.exit(main())
