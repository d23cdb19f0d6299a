"""The console's forms: a test (square, sine, step, chirp, CSV), a sweep (with its Bode view),
a campaign, and the controller's settings. Each field is checked as typed (the problem named
at once, never a character dropped or changed); the whole form is checked again by
``bench.tui.operations`` before anything is sent."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rich.text import Text
from textual.app import ComposeResult
from textual.widget import Widget
from textual.widgets import Button, DataTable, Input, Label, RadioSet, Static

import protocol as p
from bench.errors import FormError
from bench.tui.messages import ApplyRequested, LoadCampaignRequested, StartRequested
from bench.tui.operations import (
    CONTROLLERS,
    FEEDBACKS,
    PROFILE_NAMES,
    SWEEP_CONTROLLERS,
    SWEEP_METHODS,
    WAVEFORM_FIELDS,
    WAVEFORMS,
    field_problem,
    parse_request,
    parse_sweep,
)
from bench.tui.screens.pick_file import PickFileScreen, picker_root
from bench.tui.widgets.choice import Choice
from bench.tui.widgets.field import Field
from bench.tui.widgets.layout import Column, Row
from bench.tui.widgets.plot import BodePlot
from bench.tui.widgets.progress import ProgressLine

PROFILE_LABELS = {"standard": "500 Hz", "full-rate": "2 kHz"}  # the telemetry rate; short: one row
CONTROLLER_LABELS = {"pid": "PID", "mpid": "mPID", "both": "both"}  # short: one row at 80x24
TEST_FIELDS = ("amplitude", "freq", "cycles", "hold", "f0", "f1", "duration", "path")
TEST_DEFAULTS = {
    "amplitude": ("amp deg", "10"),
    "freq": ("f Hz", "1"),
    "cycles": ("cycles", "2"),
    "hold": ("hold s", "1"),
    "f0": ("f0 Hz", "0.2"),
    "f1": ("f1 Hz", "2"),
    "duration": ("dur s", "10"),
    "path": ("CSV", ""),
}


def radio_set(
    set_id: str,
    choices: Iterable[str],
    labels: dict[str, str] | None = None,
    prefix: str = "",
) -> Any:
    """A compact RadioSet of Choice buttons (the first selected), ids ``{prefix}-{choice}``
    (the prefix is the set's id unless given)."""
    prefix = prefix or set_id
    buttons = [
        Choice((labels or {}).get(name, name), value=index == 0, id=f"{prefix}-{name}")
        for index, name in enumerate(choices)
    ]
    return RadioSet(*buttons, id=set_id, compact=True)


def pressed(widget: Widget, set_id: str, choices: tuple[str, ...]) -> str:
    index = widget.query_one(f"#{set_id}", RadioSet).pressed_index
    return choices[index] if 0 <= index < len(choices) else ""


class FieldCheck(Widget):
    """A form whose Inputs are checked as typed, with a one-line message under it."""

    message_id = "form-message"
    _message_field = ""
    #: the fin's travel limit the form checks amplitudes against: the OBC's (CONFIG_REPORT)
    #: once connected (``set_fin_limit``)
    fin_limit_deg: float = p.FIN_LIMIT_DEG

    def set_fin_limit(self, fin_limit_deg: float) -> bool:
        """The OBC's limit from now on, the form checked against it at once (a default
        amplitude beyond it is named before Start is pressed); False: the form breaks it."""
        self.fin_limit_deg = fin_limit_deg
        if not self.is_mounted:
            return True
        problem = self.whole_problem()
        self._mark(
            None if problem is None else str(problem), "" if problem is None else problem.field
        )
        return problem is None

    def whole_problem(self) -> FormError | None:
        """What the whole form, as it stands, would be refused for (the limits that depend on
        several fields: the fin limit, the rate limit, the longest run); None: nothing."""
        return None

    def on_input_changed(self, event: Input.Changed) -> None:
        """A wrong value is named at once, with the limit it breaks; a corrected one clears
        its error (and so does a change elsewhere that makes the form whole again)."""
        name = event.input.id or ""
        problem = field_problem(name, event.value)
        field = name
        if problem is None:
            whole = self.whole_problem()
            if whole is not None:
                problem, field = str(whole), whole.field
        self._mark(problem, field)

    def _mark(self, problem: str | None, field: str) -> None:
        """``problem`` shown, on ``field``; None: the error marks and message cleared."""
        for widget in self.query(Input):
            widget.set_class(problem is not None and widget.id == field, "error")
        if problem is not None:
            self.show_message(problem, error=True, field=field)
        elif self._message_field:
            self.show_message("")

    def show_message(self, text: str | Text, *, error: bool = False, field: str = "") -> None:
        message = self.query_one(f"#{self.message_id}", Static)
        message.update(text)  # up to two lines (a re-layout: messages are rare)
        message.set_class(error, "error")
        self._message_field = field
        if field:
            for widget in self.query(f"#{field}"):
                widget.add_class("error")


class TestForm(FieldCheck):
    """Waveform, controller, telemetry profile, the waveform's parameters (only those that
    apply are shown), Start / Stop / E-STOP and the progress."""

    __test__ = False  # not a pytest test class

    def compose(self) -> ComposeResult:
        with Row(classes="form-row"):
            yield Label("wave", classes="form-label")
            yield radio_set("waveform", WAVEFORMS, prefix="wave")
        with Row(classes="form-row"):
            yield Label("ctrl", classes="form-label")
            yield radio_set("controller", CONTROLLERS, prefix="ctrl")
            yield Label("rate", classes="form-label")
            yield radio_set("profile", PROFILE_NAMES, PROFILE_LABELS)
        with Row(classes="form-row", id="test-fields"):
            for name in TEST_FIELDS:
                label, value = TEST_DEFAULTS[name]
                yield Label(label, classes="form-label", id=f"label-{name}")
                yield Field(value, id=name, compact=True, classes=f"field-{name}")
        with Row(classes="form-row"):
            yield Button("Start F5", id="start", variant="success", compact=True)
            yield Button("Stop Esc", id="stop", variant="warning", compact=True)
            yield Button("E-STOP F12", id="estop", variant="error", compact=True)
            yield ProgressLine(id="progress", classes="progress")
        yield Static("", id="form-message", classes="message")

    def on_mount(self) -> None:
        self._show_fields("square")

    def values(self) -> dict[str, str]:
        """The form's fields as text (checked by ``operations.parse_request``)."""
        out = {name: self.query_one(f"#{name}", Input).value for name in TEST_FIELDS}
        out["waveform"] = pressed(self, "waveform", WAVEFORMS)
        out["controller"] = pressed(self, "controller", CONTROLLERS)
        out["profile"] = pressed(self, "profile", PROFILE_NAMES)
        return out

    def _show_fields(self, kind: str) -> None:
        shown = WAVEFORM_FIELDS.get(kind, ())
        for name in TEST_FIELDS:
            self.query_one(f"#{name}", Input).display = name in shown
            self.query_one(f"#label-{name}", Label).display = name in shown

    def whole_problem(self) -> FormError | None:
        values = self.values()
        if values["waveform"] == "csv":  # the file is read (and checked) at Start
            return None
        try:
            parse_request(values, fin_limit_deg=self.fin_limit_deg)
        except FormError as error:
            return error
        return None

    def on_radio_set_changed(self, event: RadioSet.Changed) -> None:
        if event.radio_set.id == "waveform":
            self._show_fields(self.values()["waveform"])

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        self.post_message(StartRequested("test", self.values()))

    def set_progress(self, fraction: float | None) -> None:
        """Show the fraction of the waveform streamed (None: no test)."""
        self.query_one("#progress", ProgressLine).set(fraction)


class SweepForm(FieldCheck):
    """Frequencies, amplitude, cycles, settle cycles, controllers and profile; the progress
    per point, and the Bode view filling in as the points arrive."""

    message_id = "sweep-message"

    def compose(self) -> ComposeResult:
        with Row(classes="form-row"):
            yield Label("freqs Hz", classes="form-label")
            yield Field("0.1:3.0:0.1", id="sweep-freqs", compact=True)
            yield Label("amp deg", classes="form-label")
            yield Field("10", id="sweep-amplitude", compact=True)
            yield Label("cycles", classes="form-label")
            yield Field("2", id="sweep-cycles", compact=True)
            yield Label("settle", classes="form-label")
            yield Field("1", id="sweep-settle", compact=True)
        with Row(classes="form-row"):
            yield Label("ctrl", classes="form-label")
            yield radio_set("sweep-controllers", SWEEP_CONTROLLERS, CONTROLLER_LABELS)
            yield Label("rate", classes="form-label")
            yield radio_set("sweep-profile", PROFILE_NAMES, PROFILE_LABELS)
        with Row(classes="form-row"):
            yield Label("method", classes="form-label")
            yield radio_set("sweep-method", SWEEP_METHODS)  # stepped: the paper's
        with Row(classes="form-row"):
            yield Button("Start F5", id="sweep-start", variant="success", compact=True)
            yield ProgressLine(id="sweep-progress", classes="progress")
            yield Static("", id="sweep-point")
        yield Static("", id="sweep-message", classes="message")
        yield BodePlot(id="bode")

    def whole_problem(self) -> FormError | None:
        try:
            parse_sweep(self.values(), self.fin_limit_deg)
        except FormError as error:
            return error
        return None

    def values(self) -> dict[str, str]:
        names = ("sweep-freqs", "sweep-amplitude", "sweep-cycles", "sweep-settle")
        out = {name: self.query_one(f"#{name}", Input).value for name in names}
        out["sweep-controllers"] = pressed(self, "sweep-controllers", SWEEP_CONTROLLERS)
        out["sweep-profile"] = pressed(self, "sweep-profile", PROFILE_NAMES)
        out["sweep-method"] = pressed(self, "sweep-method", SWEEP_METHODS)
        return out

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        self.post_message(StartRequested("sweep", self.values()))

    def set_progress(self, fraction: float | None, text: str = "") -> None:
        self.query_one("#sweep-progress", ProgressLine).set(fraction)
        self.query_one("#sweep-point", Static).update(text, layout=False)


class ControllerForm(FieldCheck):
    """PID or modified PID, Kp / Ki / Kd with their units, feedback source and output limit;
    Apply sends CONFIG and shows the ACK (with the new configuration hash) or the NAK."""

    message_id = "ctrl-message"

    def compose(self) -> ComposeResult:
        with Column(id="ctrl-fields"):
            with Row(classes="form-row"):
                yield Label("controller", classes="form-label wide-label")
                yield radio_set("ctrl-kind", CONTROLLERS, CONTROLLER_LABELS)
            with Row(classes="form-row"):
                yield Label("feedback", classes="form-label wide-label")
                yield radio_set("feedback", FEEDBACKS)
            for name, label, unit in (
                ("kp", "Kp", "V/deg"),
                ("ki", "Ki", "V/(deg s)"),
                ("kd", "Kd", "V s/deg"),
                ("output-limit", "output limit", "V"),
            ):
                with Row(classes="form-row"):
                    yield Label(label, classes="form-label wide-label")
                    yield Field("", id=name, compact=True)
                    yield Label(unit, classes="form-unit")
                    if name == "output-limit":
                        yield Button("Apply ⏎", id="apply", variant="primary", compact=True)
                        yield Button("From OBC", id="ctrl-reload", compact=True)
            yield Static("", id="ctrl-message", classes="message")

    def values(self) -> dict[str, str]:
        out = {
            name: self.query_one(f"#{name}", Input).value
            for name in ("kp", "ki", "kd", "output-limit")
        }
        out["ctrl-kind"] = pressed(self, "ctrl-kind", CONTROLLERS)
        out["feedback"] = pressed(self, "feedback", FEEDBACKS)
        return out

    _pending: p.ConfigReport | None = None

    def on_mount(self) -> None:
        if self._pending is not None:
            self.call_after_refresh(self.load, self._pending)

    def load(self, report: p.ConfigReport) -> None:
        """Fill the form from the OBC's configuration (once composed)."""
        if not self.query("#kp"):
            self._pending = report
            return
        self._pending = None
        for name, value in (
            ("kp", report.kp_v_per_deg),
            ("ki", report.ki_v_per_deg_s),
            ("kd", report.kd_v_s_per_deg),
            ("output-limit", report.output_limit_v),
        ):
            field_input = self.query_one(f"#{name}", Input)
            field_input.value = f"{value:g}"
            field_input.remove_class("error")
        kind = p.enum_name(p.ControllerKind, report.controller).lower()
        feedback = p.enum_name(p.FeedbackSource, report.feedback).lower()
        for set_id, choice in (("ctrl-kind", kind), ("feedback", feedback)):
            for button in self.query_one(f"#{set_id}", RadioSet).query(Choice):
                if button.id == f"{set_id}-{choice}":
                    button.value = True

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "apply":
            event.stop()
            self.post_message(ApplyRequested(self.values()))

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        self.post_message(ApplyRequested(self.values()))


class CampaignPanel(FieldCheck):
    """A campaign file: its tests, progress per test, and its limit checks as they pass or
    fail."""

    message_id = "campaign-message"

    def compose(self) -> ComposeResult:
        with Row(classes="form-row"):
            yield Label("file", classes="form-label")
            yield Field(default_campaign(), id="campaign-path", compact=True)
            yield Button("Load", id="campaign-load", compact=True)
            yield Button("Browse…", id="campaign-browse", compact=True)
            yield Button("Run F5", id="campaign-start", variant="success", compact=True)
        with Row(classes="form-row"):
            yield ProgressLine(id="campaign-progress", classes="progress")
            yield Static("", id="campaign-now")
        yield Static("", id="campaign-message", classes="message")
        with Row(id="campaign-tables"):
            yield DataTable(id="campaign-tests", cursor_type="row", zebra_stripes=True)
            yield DataTable(id="campaign-limits", cursor_type="row", zebra_stripes=True)

    def on_mount(self) -> None:
        tests = self.query_one("#campaign-tests", DataTable)
        # the verdict first: in sight however long the names (the tables scroll sideways)
        tests.add_columns("status", "test", "kind", "ctrl", "OBC s")
        limits = self.query_one("#campaign-limits", DataTable)
        limits.add_columns("result", "test", "ctrl", "check", "value")
        tests.border_title = "tests"
        limits.border_title = "limit checks"

    @property
    def path(self) -> str:
        return self.query_one("#campaign-path", Input).value.strip()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "campaign-load":
            event.stop()
            self.post_message(LoadCampaignRequested(self.path))
        elif event.button.id == "campaign-browse":
            event.stop()
            self.browse()

    def browse(self) -> None:
        """Pick a campaign file in the file picker; a file picked is loaded as Load does."""
        self.app.push_screen(PickFileScreen(picker_root(self.path)), self._picked)

    def _picked(self, path: Path | None) -> None:
        if path is None:
            return
        self.query_one("#campaign-path", Input).value = str(path)
        self.post_message(LoadCampaignRequested(str(path)))

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        self.post_message(LoadCampaignRequested(self.path))


def default_campaign() -> str:
    """The paper's campaign when run from the repository, else nothing."""
    for candidate in (Path("campaigns/paper.toml"), Path(__file__).parents[3] / "campaigns"):
        if candidate.is_file():
            return str(candidate)
        if candidate.is_dir() and (candidate / "paper.toml").is_file():
            return str(candidate / "paper.toml")
    return ""
