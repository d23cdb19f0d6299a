"""Drive the real terminal UI in tmux as a person would: start ``bench`` in a tmux window of a
given size, read the screen (``tmux capture-pane``), press keys (``tmux send-keys``), and check
what a person would look for. Runs on the embedded emulated OBC in a temporary directory.

The walk: the connect screen (emulated OBC preselected) and Enter; the console with the OBC's
identity, DISARMED and the recording badge; a sine typed into the test form (waveform chosen
with the arrow keys, the amplitude typed over) and started with F5; its progress; E-STOP (F12)
pressed while the cursor is in a field, the state ESTOP and the typed text not swallowing it;
Reset (F9); the help screen (F1) and back (Esc); the controller tab (F6); Ctrl+Q, and the session
file left complete.

    .venv/bin/python scripts/tui_tmux.py                # 80x24 and 160x48
    .venv/bin/python scripts/tui_tmux.py --size 80x24 --keep   # leave the tmux session open

Exit status 0 when every check passed; each failed check prints the screen it saw.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / ".venv" / "bin" / "bench"


class Failed(Exception):
    pass


class Terminal:
    """One tmux session running a command at a fixed size."""

    def __init__(self, name: str, columns: int, rows: int, command: str, cwd: Path) -> None:
        self.name = name
        size = ["-x", str(columns), "-y", str(rows)]
        subprocess.run(
            ["tmux", "new-session", "-d", "-s", name, *size, "-c", str(cwd), command], check=True
        )
        # the window keeps its size whatever client attaches (none does)
        subprocess.run(["tmux", "set-option", "-t", name, "window-size", "manual"], check=False)

    def screen(self) -> str:
        done = subprocess.run(
            ["tmux", "capture-pane", "-p", "-t", self.name],
            capture_output=True,
            text=True,
            check=False,
        )
        return done.stdout

    def alive(self) -> bool:
        return (
            subprocess.run(["tmux", "has-session", "-t", self.name], capture_output=True).returncode
            == 0
        )

    def keys(self, *keys: str, literal: bool = False) -> None:
        command = ["tmux", "send-keys", "-t", self.name] + (["-l"] if literal else [])
        subprocess.run([*command, *keys], check=True)
        time.sleep(0.3)

    def type(self, text: str) -> None:
        for char in text:  # one key at a time, as typed
            self.keys(char, literal=True)

    def wait_for(self, what: str, check: Callable[[str], bool], timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        screen = ""
        while time.monotonic() < deadline:
            screen = self.screen()
            if check(screen):
                return screen
            time.sleep(0.25)
        raise Failed(f"{what} (not seen in {timeout:g} s); the screen:\n{screen}")

    def close(self) -> None:
        subprocess.run(["tmux", "kill-session", "-t", self.name], capture_output=True)


def has(*texts: str) -> Callable[[str], bool]:
    return lambda screen: all(text in screen for text in texts)


def walk(columns: int, rows: int, keep: bool) -> list[str]:
    """The walk at one size; the failures (empty: all passed)."""
    failures: list[str] = []
    folder = Path(tempfile.mkdtemp(prefix=f"tui-tmux-{columns}x{rows}-"))
    name = f"afc-tui-{columns}x{rows}-{int(time.time())}"
    # the exit status lands in a file once the UI has ended (the pane then closes)
    command = f"{shlex.quote(str(BENCH))}; echo $? > exit-status"
    term = Terminal(name, columns, rows, command, folder)
    steps: list[tuple[str, Callable[[], None]]] = []

    def step(label: str) -> Callable[[Callable[[], None]], Callable[[], None]]:
        def register(function: Callable[[], None]) -> Callable[[], None]:
            steps.append((label, function))
            return function

        return register

    @step("the connect screen, the emulated OBC preselected")
    def _connect_screen() -> None:
        texts = ("connect to the OBC", "emulated OBC", "lockstep", "parameter file", "E-STOP")
        term.wait_for("the connect screen, lockstep, parameter file, E-STOP", has(*texts))

    @step("Enter connects: identity, DISARMED, recording")
    def _connected() -> None:
        term.keys("Enter")
        texts = ("SIM-OBC", "DISARMED", "● REC", "session.mcap", "msg", "Start F5", "E-STOP F12")
        term.wait_for("the console: identity, state, recording", has(*texts), timeout=60)

    @step("a sine typed into the form (Tab, typing, Shift+Tab, arrows) and started with F5")
    def _sine() -> None:
        term.keys("F2")
        tab_to_amplitude(term)
        term.keys("BSpace")
        term.type("5")
        term.keys("Tab", "Tab")  # frequency, cycles (a field selects its text on the focus)
        term.type("30")
        term.wait_for(
            "the amplitude 5 and 30 cycles typed",
            lambda s: field(s, "amp deg") == "5" and field(s, "cycles") == "30",
            timeout=5,
        )
        for _ in range(5):  # back to the waveform choice: cycles, f, amp, rate, ctrl, wave
            term.keys("BTab")
        term.keys("Right")
        term.keys("Enter")
        term.wait_for("the sine chosen", has("▐●▌ sine"), timeout=5)
        term.keys("F5")
        term.wait_for("the sine running (ARMED)", lambda s: state(s) == "ARMED", timeout=30)

    @step("E-STOP (F12) during the sine: ESTOP, latched, Reset offered")
    def _estop() -> None:
        term.keys("F12")
        term.wait_for(
            "ESTOP and F9 Reset in the footer",
            lambda s: state(s) == "ESTOP" and "F9 Reset" in s,
            timeout=10,
        )

    @step("Reset (F9): DISARMED again")
    def _reset() -> None:
        term.keys("F9")
        term.wait_for("DISARMED after Reset", lambda s: state(s) == "DISARMED")

    @step("E-STOP (Ctrl+X) while typing in a field: ESTOP, the typing kept; Reset")
    def _estop_typing() -> None:
        tab_to_amplitude(term)  # the fields are editable again
        term.type("7")
        term.keys("C-x")
        term.wait_for(
            "ESTOP with the amplitude typed (97) still shown",
            lambda s: state(s) == "ESTOP" and field(s, "amp deg") == "97",
            timeout=10,
        )
        term.keys("F9")
        term.wait_for("DISARMED after Reset", lambda s: state(s) == "DISARMED")

    @step("the help screen (F1) and back (Esc)")
    def _help() -> None:
        term.keys("F1")
        screen = term.wait_for("the help screen", has("E-STOP", "F12"), timeout=10)
        if "help" not in screen.lower():
            raise Failed(f"no help screen:\n{screen}")
        term.keys("Escape")
        term.wait_for("the console again", has("Start F5"))

    @step("the controller tab (F6): gains with units")
    def _controller() -> None:
        term.keys("F6")
        term.wait_for("the controller form", has("Kp", "V/deg", "Apply"))

    @step("Ctrl+Q quits, the session file complete")
    def _quit() -> None:
        term.keys("C-q")
        deadline = time.monotonic() + 30
        status = folder / "exit-status"
        while time.monotonic() < deadline and not status.exists():
            time.sleep(0.25)
        if not status.exists():
            raise Failed(f"the UI did not end after Ctrl+Q:\n{term.screen()}")
        code = status.read_text().strip()
        sessions = list(folder.glob("out/bench-*/session.mcap"))
        if code != "0" or not sessions:
            raise Failed(f"exit status {code}, session files {sessions}")
        info = subprocess.run(
            [str(BENCH), "info", "--json", str(sessions[0])],
            capture_output=True,
            text=True,
            check=False,
        )
        if info.returncode != 0 or json.loads(info.stdout).get("truncated") is not False:
            raise Failed(f"bench info on the session:\n{info.stdout}{info.stderr}")

    try:
        for label, function in steps:
            try:
                function()
                print(f"  ok    {label}")
            except Failed as failure:
                print(f"  FAIL  {label}\n{failure}")
                failures.append(label)
                break  # the later steps build on this one
    finally:
        if keep:
            print(f"  tmux session {name} left open (tmux attach -t {name})")
        else:
            term.close()
            shutil.rmtree(folder, ignore_errors=True)
    return failures


def tab_to_amplitude(term: Terminal) -> None:
    """Tab until the cursor is in the amplitude field, as a person looks where it is: a digit
    typed there replaces its text (a field selects its text when it gets the focus), elsewhere it
    does nothing. Each probe waits for the screen to show it (a slow redraw is not a miss)."""
    for _ in range(30):
        term.keys("Tab")
        term.type("9")
        try:
            term.wait_for("", lambda s: field(s, "amp deg") == "9", timeout=1.5)
            return
        except Failed:
            continue
    raise Failed(f"Tab never reached the amplitude field:\n{term.screen()}")


def state(screen: str) -> str:
    """The OBC state badge (the end of the top line)."""
    lines = screen.splitlines()
    words = lines[0].split("  ") if lines else []
    return words[-1].strip() if words else ""


def field(screen: str, label: str) -> str:
    """The value shown after ``label`` in a form row (the first such row)."""
    for line in screen.splitlines():
        at = line.find(label + " ")
        if at >= 0:
            rest = line[at + len(label) :].split()
            return rest[0] if rest else ""
    return ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", action="append", help="COLSxROWS (default: 80x24 and 160x48)")
    parser.add_argument("--keep", action="store_true", help="leave the tmux session open")
    args = parser.parse_args()
    if shutil.which("tmux") is None:
        print("tmux is not installed (apt-get install tmux)", file=sys.stderr)
        return 2
    if not BENCH.exists():
        print(f"{BENCH} not found: pip install -e . in .venv first", file=sys.stderr)
        return 2
    failed = 0
    for size in args.size or ["80x24", "160x48"]:
        columns, rows = (int(n) for n in size.lower().split("x"))
        print(f"{columns}x{rows}:")
        failed += len(walk(columns, rows, args.keep))
    print("all checks passed" if not failed else f"{failed} size(s) failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
