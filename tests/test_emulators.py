"""End to end through the emulators: ``tecctl emulate`` + ``tecctl excite`` over loopback TCP
(two processes), a pseudo-terminal, the ASCII protocol and a python-can virtual bus (the transports, in real time);
fault-spec parsing; watchdogs on an injected clock. The driver contract over every board is in
test_drivers.py, on a virtual clock."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.clock import VirtualClock
from tecctl.commands.emulate import make_emulator
from tecctl.errors import ConfigError
from tecctl_drivers.emulators.ascii_emu import ArroyoBoard
from tecctl_drivers.emulators.board import Fault, FaultPlan, PlantBoard, parse_fault
from tecctl_drivers.emulators.mecom_emu import MeComBoard
from tecctl_drivers.mecom import build_frame, encode_int32, set_payload

TECCTL = [sys.executable, "-m", "tecctl"]


def _meta(out: Path) -> dict[str, Any]:
    return json.loads((out / "meta.json").read_text())


@pytest.fixture
def emulate_proc(request: pytest.FixtureRequest) -> Iterator[str]:
    """``tecctl emulate`` in its own process; yields the line it prints (URL or pty path)."""
    args = request.param
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([*TECCTL, "emulate", *args, "--duration", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        where = proc.stdout.readline().strip()
        assert where, proc.stderr.read() if proc.stderr else ""
        yield where
    finally:
        proc.terminate()
        proc.wait(5)


@pytest.mark.parametrize("emulate_proc", [["mecom", "--tcp", "0", "--module", "SN0042"]],
                         indirect=True)
def test_excite_mecom_over_tcp_two_processes(emulate_proc: str, tmp_path: Path) -> None:
    assert emulate_proc.startswith("socket://127.0.0.1:")
    out = tmp_path / "log"
    r = subprocess.run([*TECCTL, "excite", "--driver", "mecom", "--port", emulate_proc,
                        "--profile", "quick", "--duration", "3", "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["samples"] == 30
    meta = _meta(out)
    assert meta["complete"] and meta["device"]["identification"].startswith("TEC-1091")


@pytest.mark.parametrize("emulate_proc", [["mecom", "--pty"]], indirect=True)
def test_excite_mecom_through_a_pty(emulate_proc: str, tmp_path: Path) -> None:
    assert emulate_proc.startswith("/dev/")
    r = CliRunner().invoke(app, ["excite", "--driver", "mecom", "--port", emulate_proc,
                                 "--profile", "quick", "--duration", "1.5",
                                 "--out", str(tmp_path / "log")])
    assert r.exit_code == 0, r.output
    assert _meta(tmp_path / "log")["n_samples"] == 15


def test_excite_ascii_over_tcp(tmp_path: Path) -> None:
    emu = make_emulator("ascii", tcp=0)
    try:
        r = CliRunner().invoke(app, ["excite", "--driver", "ascii", "--port", emu["where"],
                                     "--profile", "quick", "--duration", "1.5",
                                     "--out", str(tmp_path / "log")])
    finally:
        emu["stop"]()
    assert r.exit_code == 0, r.output
    meta = _meta(tmp_path / "log")
    assert meta["complete"] and meta["device"]["table"] == "arroyo-tecsource"
    assert not emu["plant"].output_on


def test_excite_can_on_a_virtual_bus(tmp_path: Path) -> None:
    emu = make_emulator("can", interface="virtual", channel="tecctl-e2e")
    try:
        r = CliRunner().invoke(app, ["excite", "--driver", "can", "--interface", "virtual",
                                     "--channel", "tecctl-e2e", "--profile", "quick",
                                     "--duration", "1.5", "--out", str(tmp_path / "log")])
    finally:
        emu["stop"]()
    assert r.exit_code == 0, r.output
    assert _meta(tmp_path / "log")["n_samples"] == 15


def test_driver_refuses_options_it_does_not_take(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["excite", "--driver", "mecom", "--port", "loop://",
                                 "--interface", "virtual", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "does not take --interface" in r.output


def test_emulate_rejects_bad_usage() -> None:
    r = CliRunner().invoke(app, ["emulate", "ascii", "--tcp", "0", "--fault", "badcrc"])
    assert r.exit_code == 2 and "does not apply" in r.output
    r = CliRunner().invoke(app, ["emulate", "toaster"])
    assert r.exit_code == 2


# -- fault specs and watchdogs ----------------------------------------------------------------
def test_fault_spec_parsing() -> None:
    assert parse_fault("drop") == Fault("drop")
    assert parse_fault("error5@30+") == Fault("error", 5, 30, None, True)
    assert parse_fault("disconnect@2.5s") == Fault("disconnect", None, None, 2.5, False)
    for bad in ("explode", "error", "drop7", "drop@0", "drop@1.5"):
        with pytest.raises(ConfigError):
            parse_fault(bad)


def test_fault_plan_counts_requests_and_time() -> None:
    plan = FaultPlan.parse(["drop@2", "garble@3+", "delay@1.0s"])
    fired = [[f.name for f in plan.on_request(t)] for t in (0.0, 0.1, 0.2, 1.5, 1.6)]
    assert fired == [[], ["drop"], ["garble"], ["garble", "delay"], ["garble"]]


def test_mecom_emulator_watchdog_on_injected_clock() -> None:
    clock = VirtualClock()
    emu = MeComBoard(PlantBoard(clock=clock, watchdog_s=1.0))
    emu.feed(build_frame(0, 1, set_payload(2010, encode_int32(1))))
    assert emu.board.output_on
    clock.advance(0.9)
    emu.tick()
    assert emu.board.output_on
    clock.advance(0.2)
    emu.tick()
    assert not emu.board.output_on and emu.store[2010] == 0


def test_ascii_emulator_watchdog_and_plant_follow_the_clock() -> None:
    clock = VirtualClock()
    board = PlantBoard(clock=clock, watchdog_s=1.0, noise=False)
    emu = ArroyoBoard(board)
    emu.feed(b"TEC:MODE:ITE\nTEC:ITE 1.0\nTEC:OUT 1\n")
    t0 = board.plant.state.tc
    clock.advance(0.5)
    emu.tick()
    assert board.output_on and board.plant.state.tc > t0
    clock.advance(1.0)
    emu.tick()
    assert not board.output_on and board.watchdog_trips == 1
