"""The connect screen: the embedded emulated OBC (speed, lockstep, parameter file), a serial
port (listed with its description), or a pyserial URL (``socket://``, ``rfc2217://``), at a baud
rate, or a CAN bus through any python-can interface (``INTERFACE:CHANNEL[@BITRATE]``, as
``bench --can``). A failed connection stays here with the reason; the OBC's identity shows once
the handshake is done."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from rich.text import Text
from textual import work
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Button, Footer, Input, Label, OptionList, RadioSet, Static
from textual.widgets.option_list import Option

from bench.canport import PORT_PREFIX, parse_can_spec
from bench.link import time_scale_problem
from bench.runner import SessionOptions
from bench.serialports import serial_ports
from bench.tui.messages import ConnectRequested
from bench.tui.widgets.choice import Choice, Tick
from bench.tui.widgets.field import Field

SOURCES = ("emulator", "serial", "url", "can")
SOURCE_LABELS = {
    "emulator": "emulated OBC",
    "serial": "serial port",
    "url": "URL",
    "can": "CAN bus",
}
URL_SCHEMES = ("socket://", "rfc2217://", "loop://", "spy://", "hwgrep://", "alt://")


def _source_of(port: str | None) -> str:
    """Which source a port given on the command line is (``bench --port/--can``)."""
    if port is None:
        return "emulator"
    if port.startswith(PORT_PREFIX):
        return "can"
    return "url" if "://" in port else "serial"


def list_serial_ports() -> list[tuple[str, str]]:
    """(path to connect to, description) of the serial ports pyserial finds, sorted by device:
    the path is the port's /dev/serial/by-id link where it has one (it survives a replug)."""
    out = []
    for port in serial_ports():
        now = f", now {port.device}" if port.stable_path else ""
        out.append((port.path, f"{port.description} [{port.hwid}]{now}"))
    return out


class ConnectScreen(Screen[None]):
    """Choose the OBC; Enter (or the Connect button) connects."""

    AUTO_FOCUS = "#connect"
    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (110, "-wide")]  # noqa: RUF012

    def __init__(self, defaults: SessionOptions, error: str = "") -> None:
        super().__init__()
        self.defaults = defaults
        self.first_error = error
        self.ports: list[tuple[str, str]] = []

    def compose(self) -> ComposeResult:
        d = self.defaults
        source = _source_of(d.port)
        with Vertical(id="connect-box"):
            yield Static(Text("afc-bench: connect to the OBC", "bold"), id="connect-title")
            with RadioSet(id="source", compact=True):
                for name in SOURCES:
                    yield Choice(SOURCE_LABELS[name], value=name == source, id=f"source-{name}")
            with Vertical(id="emulator-options", classes="source-options"):
                with Horizontal(classes="form-row"):
                    yield Label("speed x", classes="form-label wide-label")
                    yield Field(f"{d.speed:g}", id="speed", compact=True)
                    yield Tick(
                        "lockstep (as fast as possible)", d.lockstep, id="lockstep", compact=True
                    )
                with Horizontal(classes="form-row"):
                    yield Label("parameter file", classes="form-label wide-label")
                    params = str(d.emulator_params) if d.emulator_params else ""
                    yield Field(params, id="params", compact=True, placeholder="(built-in)")
            with Vertical(id="serial-options", classes="source-options"):
                with Horizontal(classes="form-row"):
                    yield Label("serial ports", classes="form-label wide-label")
                    yield Button("Rescan", id="rescan", compact=True)
                yield OptionList(id="ports")
            with Vertical(id="url-options", classes="source-options"):
                with Horizontal(classes="form-row"):
                    yield Label("URL", classes="form-label wide-label")
                    url = d.port if d.port and "://" in d.port else ""
                    yield Field(url, id="url", compact=True, placeholder="socket://host:port")
            with Vertical(id="can-options", classes="source-options"):
                with Horizontal(classes="form-row"):
                    yield Label("CAN bus", classes="form-label wide-label")
                    bus = d.port.removeprefix(PORT_PREFIX) if source == "can" and d.port else ""
                    yield Field(bus, id="can", compact=True, placeholder="slcan:/dev/ttyACM0@1M")
            with Horizontal(classes="form-row", id="baud-row"):
                yield Label("baud", classes="form-label wide-label")
                yield Field(str(d.baud), id="baud", compact=True)
            with Horizontal(classes="form-row"):
                yield Button("Connect ⏎", id="connect", variant="success", compact=True)
                yield Button("Replay a recording ^o", id="replay", compact=True)
            yield Static("", id="connect-status", classes="message")
            yield Static(
                Text(
                    f"recording to {d.out_dir}/session.mcap once connected; F1 help, Ctrl+Q quits",
                    "grey50",
                ),
                id="connect-hint",
            )
        yield Footer()

    def on_mount(self) -> None:
        self._show_source()
        self._scan_ports()
        if self.first_error:
            self.show_failure(self.first_error)
        else:
            self.show_status("Enter connects (the emulated OBC is selected: no hardware needed)")

    # ------------------------------------------------------------------ the form

    @property
    def source(self) -> str:
        index = self.query_one("#source", RadioSet).pressed_index
        return SOURCES[index] if 0 <= index < len(SOURCES) else "emulator"

    def _show_source(self) -> None:
        source = self.source
        for name in SOURCES:
            self.query_one(f"#{name}-options").display = name == source
        self.query_one("#baud-row").display = source in ("serial", "url")  # CAN: in its spec

    def on_radio_set_changed(self, event: RadioSet.Changed) -> None:
        if event.radio_set.id == "source":
            self._show_source()

    @work(thread=True, group="ports", exit_on_error=False)
    def _scan_ports(self) -> None:
        try:
            ports = list_serial_ports()
        except Exception as error:  # a broken udev or sysfs: say so, keep the screen
            self.app.call_from_thread(self.show_status, f"could not list serial ports: {error}")
            return
        self.app.call_from_thread(self._show_ports, ports)

    def _show_ports(self, ports: list[tuple[str, str]]) -> None:
        self.ports = ports
        listing = self.query_one("#ports", OptionList)
        listing.clear_options()
        if not ports:
            listing.add_option(Option("no serial ports found", disabled=True))
            return
        for device, description in ports:
            listing.add_option(Option(f"{device}  {description}", id=device))
        listing.highlighted = 0

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "connect":
            self.connect()
        elif event.button.id == "rescan":
            self._scan_ports()
        elif event.button.id == "replay":
            self.app.call_later(self.app.run_action, "replay")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        self.connect()

    def on_option_list_option_selected(self, event: OptionList.OptionSelected) -> None:
        self.connect()

    def options(self) -> SessionOptions:
        """The chosen connection as session options; ValueError says what is wrong."""
        d = self.defaults
        source = self.source
        if source == "emulator":
            text = self.query_one("#speed", Input).value.strip()
            try:
                speed = float(text)
            except ValueError:
                raise ValueError(f"speed: {text!r} is not a number") from None
            if not (math.isfinite(speed) and speed > 0):
                raise ValueError(f"speed: must be a finite number > 0, got {text!r}")
            lockstep = self.query_one("#lockstep", Tick).value
            problem = time_scale_problem(speed)
            if problem and not lockstep:  # said now, not after a start-up
                problem = problem.replace("--lockstep", "tick lockstep")
                raise ValueError(f"speed: {text} is {problem}")
            params_text = self.query_one("#params", Input).value.strip()
            params = Path(params_text) if params_text else None
            if params is not None and not params.is_file():
                raise ValueError(f"parameter file: {params_text} is not a file")
            return replace(d, port=None, speed=speed, lockstep=lockstep, emulator_params=params)
        if source == "can":  # INTERFACE:CHANNEL[@BITRATE]; CanSpecError is a ValueError
            spec = parse_can_spec(self.query_one("#can", Input).value.strip())
            return replace(d, port=spec.port, speed=1.0, lockstep=False)
        baud_text = self.query_one("#baud", Input).value.strip()
        try:
            baud = int(baud_text)
        except ValueError:
            raise ValueError(f"baud: {baud_text!r} is not a whole number") from None
        if baud <= 0:
            raise ValueError(f"baud: must be > 0, got {baud}")
        if source == "url":
            url = self.query_one("#url", Input).value.strip()
            if not url.startswith(URL_SCHEMES):
                raise ValueError(
                    f"URL: {url!r} is not a pyserial URL (socket://host:port, rfc2217://...)"
                )
            port = url
        else:
            listing = self.query_one("#ports", OptionList)
            index = listing.highlighted
            if index is None or not self.ports or index >= len(self.ports):
                raise ValueError("serial port: none chosen (none found? Rescan, or use a URL)")
            port = self.ports[index][0]
        return replace(d, port=port, baud=baud, speed=1.0, lockstep=False)

    def connect(self) -> None:
        try:
            options = self.options()
        except ValueError as error:
            self.show_failure(str(error))
            return
        where = "the emulated OBC" if options.port is None else options.port
        self.show_status(f"connecting to {where}…")
        self.query_one("#connect", Button).disabled = True
        self.post_message(ConnectRequested(options))

    # ------------------------------------------------------------------ the app's answers

    def show_status(self, text: str | Text) -> None:
        status = self.query_one("#connect-status", Static)
        status.update(text)
        status.remove_class("error")

    def show_failure(self, reason: str) -> None:
        status = self.query_one("#connect-status", Static)
        status.update(Text(f"not connected: {reason}"))
        status.add_class("error")
        self.query_one("#connect", Button).disabled = False

    def show_identity(self, identity: Any) -> None:
        self.show_status(Text.assemble(("connected: ", "bold green"), identity))
