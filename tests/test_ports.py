"""Issue 18: `tecctl ports` lists the serial ports and `--scan PORT` finds the MeCom boards
answering on one — here an emulated board at address 3, over TCP and over a pseudo-terminal."""

from __future__ import annotations

import json

import pytest
from test_excite_cli import assert_clean_error
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.commands.emulate import make_emulator


def test_ports_lists_what_pyserial_lists(monkeypatch: pytest.MonkeyPatch) -> None:
    from serial.tools import list_ports
    from serial.tools.list_ports_common import ListPortInfo

    usb = ListPortInfo("/dev/ttyUSB7")
    usb.description, usb.hwid = "TEC-1091 bench", "USB VID:PID=0403:6015 SER=DK0ABC"
    monkeypatch.setattr(list_ports, "comports", lambda: [usb])
    r = CliRunner().invoke(app, ["ports", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["ports"] == [{"device": "/dev/ttyUSB7", "description": "TEC-1091 bench",
                                     "hwid": "USB VID:PID=0403:6015 SER=DK0ABC"}]
    r = CliRunner().invoke(app, ["ports"])
    assert "/dev/ttyUSB7  TEC-1091 bench" in r.stdout


@pytest.mark.parametrize("transport", ["tcp", "pty"])
def test_scan_finds_the_board_and_its_address(transport: str) -> None:
    emu = make_emulator("mecom", tcp=0 if transport == "tcp" else None, pty=transport == "pty",
                        address=3)
    try:
        r = CliRunner().invoke(app, ["ports", "--scan", emu["where"], "--max-address", "5",
                                     "--json"])
        assert r.exit_code == 0, r.output
        found = json.loads(r.stdout)["found"]
        assert [f["address"] for f in found] == [3]
        assert found[0]["identification"]  # the board's ?IF answer
        assert emu["board"].requests == 1  # the others went unanswered; nothing was written
        r = CliRunner().invoke(app, ["ports", "--scan", emu["where"], "--max-address", "2"])
        assert r.exit_code == 0 and "no MeCom board answers" in r.stdout
    finally:
        emu["stop"]()


def test_scan_of_a_port_that_does_not_open(tmp_path: object) -> None:
    r = CliRunner().invoke(app, ["ports", "--scan", "/dev/tecctl-no-such-tty"])
    assert_clean_error(r, 3, "cannot open MeCom port")
    r = CliRunner().invoke(app, ["ports", "--scan", "socket://x", "--max-address", "255"])
    assert_clean_error(r, 2, "--max-address")


def test_scan_reports_its_progress_address_by_address() -> None:
    """A long scan (up to 255 timeouts) is not silent: the library reports each address asked,
    which `tecctl ports --scan` draws on a terminal."""
    from tecctl_drivers.mecom_scan import scan_mecom

    emu = make_emulator("mecom", tcp=0, address=3)
    steps: list[tuple[str, float]] = []
    try:
        hits = scan_mecom(emu["where"], range(6), progress=lambda s, f: steps.append((s, f)))
    finally:
        emu["stop"]()
    assert [h.address for h in hits] == [3]
    assert [f for _, f in steps] == [i / 6 for i in range(6)]  # one call before each address
    assert {s for s, _ in steps} == {f"scanning {emu['where']}, 6 addresses"}  # one row
