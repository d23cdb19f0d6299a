"""Bad arguments, out-of-range waveforms, corrupt files: clear errors and the right exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e


def bench(*args: str, cwd: Path | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bench.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def test_out_of_range_square_is_refused_before_anything_starts(tmp_path):
    done = bench("square", "--amplitude-deg", "12", "--freq-hz", "1", "--out", str(tmp_path))
    assert done.returncode == 2
    expected = "amplitude_deg: square peak 12.0 deg exceeds the fin limit +-10.0 deg by 2.0 deg"
    assert expected in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "session.mcap").exists()


def test_sine_with_offset_beyond_the_limit_names_the_excess(tmp_path):
    done = bench(
        "sine",
        "--amplitude-deg",
        "8",
        "--offset-deg",
        "3",
        "--freq-hz",
        "1",
        "--out",
        str(tmp_path),
    )
    assert done.returncode == 2
    assert "exceeds the fin limit" in done.stderr and "by 1" in done.stderr


@pytest.mark.parametrize(
    "args",
    [
        ("sine", "--amplitude-deg", "5", "--freq-hz", "-1"),
        ("square", "--amplitude-deg", "5"),
        ("sweep", "--freqs", "3:1:0.1"),
        ("square", "--amplitude-deg", "x", "--freq-hz", "1"),
        ("nonsense",),
    ],
)
def test_bad_arguments_exit_2_without_traceback(args, tmp_path):
    done = bench(*args, "--out", str(tmp_path)) if args[0] != "nonsense" else bench(*args)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stderr.strip()


def test_unreachable_port_is_a_link_error():
    done = bench("config", "--port", "/dev/does-not-exist")
    assert done.returncode == 3
    assert "/dev/does-not-exist" in done.stderr


def test_silent_port_is_a_link_error_naming_the_port(tmp_path):
    import os
    import pty

    master, slave = pty.openpty()
    try:
        done = bench("config", "--port", os.ttyname(slave), timeout=30)
    finally:
        os.close(master)
        os.close(slave)
    assert done.returncode == 3
    assert "no IDENT" in done.stderr


def test_profile_that_does_not_fit_the_baud_rate_is_refused(sim_obc):
    obc = sim_obc()
    done = bench("config", "--port", obc.port, "--baud", "230400", "--profile", "full-rate")
    assert done.returncode == 2
    assert "230400 baud" in done.stderr and "headroom" in done.stderr


@pytest.mark.parametrize(
    ("content", "expected"),
    [(b"", "empty"), (b"not an mcap file at all\n", "MCAP"), (b"\x89MCAP0\r\n\x01\x02", "")],
)
def test_corrupt_session_files_give_clear_errors(tmp_path, content, expected):
    path = tmp_path / "broken.mcap"
    path.write_bytes(content)
    for command in (
        ("info", str(path)),
        ("export", str(path), "--format", "csv", "--out", str(tmp_path / "csv")),
    ):
        done = bench(*command)
        assert done.returncode == 2, (command, done.stderr)
        assert "broken.mcap" in done.stderr
        assert expected.lower() in done.stderr.lower()
        assert "Traceback" not in done.stderr


def test_a_symlink_loop_is_named_not_a_traceback(tmp_path):
    loop = tmp_path / "loop.mcap"
    loop.symlink_to(loop)
    session = tmp_path / "cut.mcap"
    session.write_bytes(b"\x89MCAP0\r\n")
    for command in (
        ("recover", str(loop)),
        ("info", str(loop)),
        ("recover", str(session), "--output", str(loop)),
    ):
        done = bench(*command)
        assert done.returncode == 2, (command, done.stderr)
        said = done.stderr.lower()
        assert "loop.mcap" in said and ("symbolic links" in said or "symlink loop" in said)
        assert "Traceback" not in done.stderr


def test_missing_session_file(tmp_path):
    done = bench("info", str(tmp_path / "nope.mcap"))
    assert done.returncode == 2
    assert "nope.mcap" in done.stderr


def test_bad_campaign_file_names_file_line_and_key(tmp_path):
    campaign = tmp_path / "bad.toml"
    campaign.write_text(
        'name = "bad"\n\n[[test]]\nname = "a"\nkind = "square"\namplitude_deg = 5\n'
        'freq_hz = 1\n\n[[test]]\nname = "b"\nkind = "sine"\namplitude_deg = 5\n'
        'freq_hz = 1\ncontroller = "lqr"\n'
    )
    done = bench("run", str(campaign), "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert f"{campaign}:14: controller" in done.stderr
    assert "lqr" in done.stderr


def test_campaign_file_with_toml_syntax_error(tmp_path):
    campaign = tmp_path / "syntax.toml"
    campaign.write_text('name = "x"\n[[test]\nkind = "square"\n')
    done = bench("run", str(campaign))
    assert done.returncode == 2
    assert "syntax.toml" in done.stderr and "line 2" in done.stderr


def test_campaign_limit_expression_errors(tmp_path):
    campaign = tmp_path / "limits.toml"
    campaign.write_text(
        'name = "x"\n[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\n'
        'limits = ["settling_time_s ~ 0.4"]\n'
    )
    done = bench("run", str(campaign))
    assert done.returncode == 2
    assert f"{campaign}:6: limits" in done.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("sine", "--amplitude-deg", "5", "--freq-hz", "1e-9"), "more than the 3600 s"),
        (("sine", "--amplitude-deg", "5", "--freq-hz", "1", "--cycles", "99999999"), "3600 s"),
        (("step", "--amplitude-deg", "5", "--hold-s", "1e9"), "more than the 3600 s"),
        (("step", "--amplitude-deg", "5", "--delay-s", "1e12"), "more than the 3600 s"),
        (("sweep", "--freqs", "1e-9"), "the 1e-09 Hz point lasts"),
        (("sweep", "--freqs", "1:3:1e-9"), "gives 2e+09 frequencies, more than the 1000"),
        (("sweep", "--freqs", "1:inf:1"), "expected START:STOP:STEP"),
        # before: the sweep measured its slower points, then stopped at the 10 Hz one
        (("sweep", "--freqs", "0.5,10"), "the 10 Hz point of the sweep: sine peak rate 628.319"),
    ],
)
def test_a_run_too_large_to_measure_is_refused_naming_the_limit(args, message, tmp_path):
    """Before: a numpy MemoryError or an OverflowError traceback."""
    done = bench(*args, "--lockstep", "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "out" / "session.mcap").exists()  # refused before the link opened


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("test = [1, 2]", "test: must be [[test]] tables; entry 1 is 1"),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\ncontrollers = 5',
            "must be pid, mpid or a list",
        ),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\ncontrollers = []',
            "must be pid, mpid or a list",
        ),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\nrise_limits = 5',
            "rise_limits: must be two fractions",
        ),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\nrepetitions = true',
            "repetitions: must be an integer",
        ),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\nsettling_band_deg = -1',
            "settling_band_deg: must be > 0 deg",
        ),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\nprofile = "fast"',
            "profile: must be standard (500 Hz) or full-rate (2 kHz)",
        ),
        (
            '[[test]]\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\nlimits = [3]',
            "limits: must be a list of strings",
        ),
    ],
)
def test_campaign_settings_of_the_wrong_type_are_named_with_their_line(body, message, tmp_path):
    campaign = tmp_path / "c.toml"
    campaign.write_text(f'name = "c"\n{body}\n')
    done = bench("run", str(campaign), "--lockstep", "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and f"{campaign}:" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('kind = "sine"\namplitude_deg = 5\nfreq_hz = 1e-9', "more than the 3600 s"),
        ('kind = "sine"\namplitude_deg = 5\nfreq_hz = 1\ncycles = 99999999', "3600 s"),
        ('kind = "step"\namplitude_deg = 5\nhold_s = 1e9', "more than the 3600 s"),
        ('kind = "sweep"\nfreqs = "1e-9"', "the 1e-09 Hz point lasts"),
        ('kind = "sweep"\nfreqs = "1:3:1e-9"', "gives 2e+09 frequencies, more than the 1000"),
        ('kind = "sweep"\nfreqs = "1:inf:1"', "expected START:STOP:STEP"),
    ],
)
def test_a_campaign_test_too_large_to_measure_is_refused_with_its_line(body, message, tmp_path):
    """The caps of the CLI's test commands hold in a campaign file too, named with file:line."""
    campaign = tmp_path / "big.toml"
    campaign.write_text(f'name = "big"\n[[test]]\nname = "big"\n{body}\n')
    done = bench("run", str(campaign), "--lockstep", "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and f"{campaign}:" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "out" / "session.mcap").exists()  # refused before the link opened


@pytest.mark.parametrize("command", [("record", "--duration-s", "1"), ("square",), ("run", "x")])
def test_an_empty_output_directory_is_refused(command, tmp_path):
    """Before: `--out ''` wrote into the current directory."""
    done = bench(*command, "--out", "", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert "--out" in done.stderr and "an empty path would write here" in done.stderr
    assert list(tmp_path.iterdir()) == []


def test_every_test_of_a_campaign_is_checked_before_the_first_runs(tmp_path):
    """Before: the first test ran, then the second's bad setting ended the campaign with exit
    2 and no results.json: what was measured was lost."""
    campaign = tmp_path / "two.toml"
    campaign.write_text(
        'name = "two"\n[[test]]\nname = "ok"\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\n'
        '[[test]]\nname = "bad"\nkind = "square"\namplitude_deg = 5\nfreq_hz = 1\n'
        "settling_band_deg = -1\n"
    )
    done = bench("run", str(campaign), "--lockstep", "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert f"{campaign}:12: settling_band_deg: must be > 0 deg" in done.stderr
    assert not (tmp_path / "out" / "session.mcap").exists()  # nothing ran


def test_paths_and_values_are_printed_literally_not_as_markup(tmp_path):
    """Before: `bench info 'out/[/x]/s.mcap'` was a Rich MarkupError traceback and `[bold]`
    vanished from a path."""
    for name in ("[/x]", "[bold]", "[[test]]"):
        path = tmp_path / name / "s.mcap"
        done = bench("info", str(path))
        assert done.returncode == 2, done.stderr
        assert str(path) in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("command", "name", "cap", "message"),
    [
        (("run", "{path}"), "huge.toml", 1_000_000, "more than the 1 MB a campaign file may be"),
        (("report", "{dir}"), "results.json", 200_000_000,
         "more than the 200 MB a results document may be"),
    ],
)  # fmt: skip
def test_an_input_file_too_large_to_be_one_is_refused_with_its_size(
    command, name, cap, message, tmp_path
):
    """Before: any file was read whole, whatever its size (issue 10: caps on file sizes)."""
    path = tmp_path / name
    with open(path, "wb") as handle:  # sparse: its size without the disk space
        handle.truncate(cap + 1_000_000)
    args = [a.format(path=path, dir=tmp_path) for a in command]
    done = bench(*args)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and str(path) in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and "MemoryError" not in done.stderr


def test_a_csv_profile_or_a_parameter_file_too_large_is_refused_with_its_size(tmp_path):
    from bench.errors import ProfileFormatError
    from bench.setpoints import CustomProfile
    from sim_obc.params import ParamsError, load_params

    profile, params = tmp_path / "p.csv", tmp_path / "params.toml"
    for path, size in ((profile, 201_000_000), (params, 2_000_000)):
        with open(path, "wb") as handle:
            handle.truncate(size)
    with pytest.raises(ProfileFormatError, match=r"p\.csv: 201\.0 MB, more than the 200 MB"):
        CustomProfile.from_csv(profile)
    with pytest.raises(ParamsError, match=r"2\.0 MB, more than the 1 MB a parameter file"):
        load_params(params)


def test_a_campaign_from_a_device_or_a_pipe_is_read_up_to_its_cap():
    """A size of 0 (a device, a pipe) is no promise: /dev/zero as a campaign file is refused
    at the cap, not read for ever."""
    done = bench("run", "/dev/zero")
    assert done.returncode == 2, done.stderr
    assert "/dev/zero: more than the 1 MB a campaign file may be" in done.stderr, done.stderr


def test_link_and_output_options_before_the_command_are_honoured(tmp_path):
    bad_params = tmp_path / "bad.toml"
    bad_params.write_text("[mechanics]\nbogus_key = 1\n")
    done = bench("--emulator-params", str(bad_params), "step", "--amplitude-deg", "5", "--lockstep")
    assert done.returncode == 2 and "mechanics.bogus_key" in done.stderr, done.stderr
    done = bench(
        "--lockstep",
        "--out",
        str(tmp_path / "before"),
        "step",
        "--amplitude-deg",
        "2",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "before" / "session.mcap").exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (("--speed", "2", "step", "--lockstep"), "--lockstep: not allowed with argument --speed"),
        (("--port", "x", "step", "--can", "socketcan:can0"), "--can: not allowed with argument"),
    ],
)
def test_exclusive_options_across_the_command_are_refused(args, message, tmp_path):
    done = bench(*args, "--amplitude-deg", "5", "--out", str(tmp_path))
    assert done.returncode == 2 and message in done.stderr, done.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (("record", "--duration-s", "inf"), "--duration-s: must be a finite number > 0, got inf"),
        (("square", "--amplitude-deg", "5", "--freq-hz", "1", "--cycles", "0"), "integer >= 1"),
        (("sweep", "--freqs", "1,2,1"), "1 Hz is given twice in '1,2,1'"),
        (("sweep", "--freqs", "0.5:1.5:5"), "the step 5 Hz is larger than the span 0.5 to 1.5"),
        (("sine", "--amplitude-deg", "0", "--freq-hz", "1"), "amplitude_deg: must not be 0"),
        (("sweep", "--freqs", "1,2", "--amplitude-deg", "0"), "amplitude_deg: must be > 0 deg"),
        (("step", "--amplitude-deg", "5", "--junit", "."), "--junit: . is a directory"),
        # a peak that rounds to 0 mdeg streamed a constant, then failed in the analysis
        (("sine", "--amplitude-deg", "1e-300", "--freq-hz", "1"), "1e-300 deg rounds to 0 on"),
        (("sweep", "--freqs", "1,2", "--amplitudes", "1,0.0004"), "0.0004 deg rounds to 0"),
        # one cycle is the settle cycle the analysis discards: it streamed, then failed
        (("sine", "--amplitude-deg", "5", "--freq-hz", "1", "--cycles", "1"), "give at least 2"),
    ],
)
def test_settings_that_cannot_give_a_result_are_refused_before_the_run(args, message, tmp_path):
    done = bench(*args, "--lockstep", "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "o" / "session.mcap").exists()


@pytest.mark.parametrize(
    "speed, message",
    [
        ("20", "--speed 20 is beyond what a real-time link can keep fed"),
        ("0.01", "--speed 0.01 is too slow for the link's timeouts"),  # it used to stream late
        ("1e-9", "use at least 0.1"),  # ... or fail as "the OBC stopped streaming"
    ],
)
def test_an_emulator_speed_the_link_cannot_follow_is_refused(speed, message, tmp_path):
    done = bench("step", "--amplitude-deg", "1", "--speed", speed, "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert not (tmp_path / "o" / "session.mcap").exists()


def test_export_keeps_existing_files_and_never_writes_over_the_session(tmp_path):
    assert (
        bench("step", "--amplitude-deg", "2", "--lockstep", "--out", str(tmp_path)).returncode == 0
    )
    session = tmp_path / "session.mcap"
    recorded = session.read_bytes()
    csv_dir = tmp_path / "csv"
    assert bench("export", str(session), "--format", "csv", "--out", str(csv_dir)).returncode == 0
    again = bench("export", str(session), "--format", "csv", "--out", str(csv_dir))
    assert again.returncode == 2 and "exists" in again.stderr and "--force" in again.stderr
    forced = bench("export", str(session), "--format", "csv", "--out", str(csv_dir), "--force")
    assert forced.returncode == 0, forced.stderr
    link = tmp_path / "link.mat"
    link.symlink_to(session)
    done = bench("export", str(session), "--format", "mat", "--out", str(link), "--force")
    assert done.returncode == 2 and "is the session being exported" in done.stderr
    assert session.read_bytes() == recorded
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded[: len(recorded) // 2])
    done = bench("export", str(cut), "--format", "mat", "--out", str(tmp_path / "cut.mat"))
    assert done.returncode == 0 and "warning: " in done.stderr and "is damaged" in done.stderr
