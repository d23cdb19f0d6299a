"""The test and sweep forms on their own (no session): every limit is named as it is typed,
on the field at fault, and cleared once the form is whole again, whichever field fixed it."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

from textual.app import App, ComposeResult
from textual.pilot import Pilot
from textual.widgets import Input, Static

from bench.tui.widgets.forms import FieldCheck, SweepForm, TestForm


class FormsApp(App[None]):
    def compose(self) -> ComposeResult:
        yield TestForm(id="form")
        yield SweepForm(id="sweep")


def run(scenario: Callable[[FormsApp, Pilot[Any]], Awaitable[None]]) -> None:
    async def main() -> None:
        app = FormsApp()
        async with app.run_test(size=(120, 40)) as pilot:
            await scenario(app, pilot)

    asyncio.run(main())


async def type_into(pilot: Pilot[Any], app: App[None], selector: str, text: str) -> None:
    """Focus a field, clear it and type ``text`` key by key, as a person does."""
    field = app.query_one(selector, Input)
    field.focus()
    await pilot.pause()
    await pilot.press("ctrl+a", "ctrl+k")
    await pilot.press(*text)
    await pilot.pause()
    assert field.value == text, (selector, field.value)


def message(app: App[None], form: str) -> str:
    widget = app.query_one(form, FieldCheck)
    return str(widget.query_one(f"#{widget.message_id}", Static).render())


def flagged(app: App[None]) -> set[str]:
    return {str(field.id) for field in app.query(Input) if field.has_class("error")}


def test_the_fin_limit_and_the_rate_limit_are_named_as_typed_on_the_field_at_fault():
    async def scenario(app: FormsApp, pilot: Pilot[Any]) -> None:
        await type_into(pilot, app, "#amplitude", "12")  # a number, but past the fin
        assert "12 deg is beyond the fin limit +-10 deg" in message(app, "#form")
        assert flagged(app) == {"amplitude"}
        await type_into(pilot, app, "#amplitude", "5")
        assert message(app, "#form") == "" and flagged(app) == set()
        assert await pilot.click("#wave-sine")
        await type_into(pilot, app, "#freq", "40")  # 5 deg at 40 Hz: past the setpoint rate
        assert "rate limit" in message(app, "#form") and flagged(app) == {"freq"}
        await type_into(pilot, app, "#amplitude", "0.1")  # fixed by another field
        assert message(app, "#form") == "" and flagged(app) == set()
        await type_into(pilot, app, "#freq", "0.0001")  # 2 cycles of 10000 s: past the longest
        assert "more than 3600 s" in message(app, "#form") and flagged(app) == {"cycles"}

    run(scenario)


def test_the_obc_fin_limit_replaces_the_default_once_connected():
    async def scenario(app: FormsApp, pilot: Pilot[Any]) -> None:
        for form in app.query(FieldCheck):
            form.set_fin_limit(8.0)
        await type_into(pilot, app, "#amplitude", "9")
        assert "beyond the fin limit +-8 deg" in message(app, "#form")
        await type_into(pilot, app, "#sweep-amplitude", "9")
        assert "within (0, 8] deg (the fin limit)" in message(app, "#sweep")
        assert flagged(app) == {"amplitude", "sweep-amplitude"}

    run(scenario)


def test_a_default_beyond_the_obcs_fin_limit_is_named_as_it_connects():
    """The forms open with 10 deg; an OBC whose limit is 5 deg has it named at once, on the
    field, before Start is pressed (and not once it is within)."""

    async def scenario(app: FormsApp, pilot: Pilot[Any]) -> None:
        await pilot.pause()
        assert [form.set_fin_limit(5.0) for form in app.query(FieldCheck)] == [False, False]
        assert "beyond the fin limit +-5 deg" in message(app, "#form")
        assert "(the fin limit)" in message(app, "#sweep")
        assert flagged(app) == {"amplitude", "sweep-amplitude"}
        assert [form.set_fin_limit(10.0) for form in app.query(FieldCheck)] == [True, True]
        assert message(app, "#form") == "" and flagged(app) == set()

    run(scenario)
