"""Serial ports are offered by the /dev/serial/by-id link that follows a USB adapter through
a replug, where udev made one (``bench ports``, the console's connect screen)."""

from __future__ import annotations

from types import SimpleNamespace

from serial.tools import list_ports

from bench import serialports
from bench.tui.screens import connect


def fake_ports(monkeypatch, tmp_path):
    """Two adapters (files standing in for their device nodes) and a built-in port; udev
    named the first adapter only."""
    dev = tmp_path / "dev"
    dev.mkdir()
    for name in ("ttyUSB1", "ttyUSB0", "ttyS0"):
        (dev / name).touch()
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    link = by_id / "usb-FTDI_FT232R_USB_UART_A50285BI-if00-port0"
    link.symlink_to(dev / "ttyUSB1")
    (by_id / "dangling").symlink_to(dev / "gone")  # an adapter udev has not cleaned up after
    monkeypatch.setattr(serialports, "BY_ID_DIR", by_id)
    monkeypatch.setattr(
        list_ports,
        "comports",
        lambda: [
            SimpleNamespace(device=str(dev / n), description=d, hwid=h)
            for n, d, h in (
                ("ttyUSB1", "FT232R USB UART", "USB VID:PID=0403:6001 SER=A50285BI"),
                ("ttyS0", "n/a", "n/a"),
                ("ttyUSB0", "CP2102", "USB VID:PID=10C4:EA60"),
            )
        ],
    )
    return dev, link


def test_a_port_with_a_by_id_link_is_offered_by_it(monkeypatch, tmp_path):
    dev, link = fake_ports(monkeypatch, tmp_path)
    ports = serialports.serial_ports()
    assert [p.device for p in ports] == [str(dev / n) for n in ("ttyS0", "ttyUSB0", "ttyUSB1")]
    assert [p.stable_path for p in ports] == [None, None, str(link)]
    assert [p.path for p in ports] == [str(dev / "ttyS0"), str(dev / "ttyUSB0"), str(link)]


def test_the_connect_screen_connects_to_the_by_id_link_and_names_the_device(monkeypatch, tmp_path):
    dev, link = fake_ports(monkeypatch, tmp_path)
    listed = connect.list_serial_ports()
    assert listed[2] == (
        str(link),
        f"FT232R USB UART [USB VID:PID=0403:6001 SER=A50285BI], now {dev / 'ttyUSB1'}",
    )
    assert listed[0] == (str(dev / "ttyS0"), "n/a [n/a]")


def test_no_by_id_folder_leaves_the_devices(monkeypatch, tmp_path):
    fake_ports(monkeypatch, tmp_path)
    monkeypatch.setattr(serialports, "BY_ID_DIR", tmp_path / "none")
    assert all(p.stable_path is None for p in serialports.serial_ports())


def test_bench_ports_gives_the_by_id_link_as_the_port(monkeypatch, tmp_path, capsys):
    from bench import cli

    dev, link = fake_ports(monkeypatch, tmp_path)
    monkeypatch.setattr(cli.out, "width", 400)
    assert cli.main(["ports"]) == 0
    text = capsys.readouterr().out
    row = next(line for line in text.splitlines() if "FT232R" in line)
    assert row.split("│")[1].strip() == str(link)
    assert row.split("│")[2].strip() == str(dev / "ttyUSB1")
    assert "reconnects to the path it was given" in text
