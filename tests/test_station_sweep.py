"""Issue 20 item 4: several modules per station — a MeCom line of several addresses in the
emulator, drivers sharing one port, one ``excite`` sweeping several modules at once with each
module's log and record entry, and every way out leaving every module's output off.

Everything runs on virtual clocks (the emulated line behind a ``script://`` port, or the
simulator), so nothing sleeps and every result is deterministic.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from scripted_port import PEERS, BoardLink
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.clock import VirtualClock
from tecctl.db import CalibrationDB
from tecctl.log import load_log
from tecctl_drivers.emulators import mecom_emu
from tecctl_drivers.emulators.board import FaultPlan, PlantBoard
from tecctl_drivers.mecom import (
    OBJECT_TEMPERATURE,
    MeComDriver,
    build_frame,
    encode_float32,
    read_payload,
    set_payload,
)

SERIALS = ["SN7101", "SN7102", "SN7103"]
PERIOD = 0.1


class Line:
    """Three emulated boards at addresses 1, 2, 3 on one line behind ``script://NAME``, on one
    virtual clock; every request a board takes is logged with its time."""

    def __init__(self, name: str, faults: dict[int, list[str]] | None = None) -> None:
        self.clock = VirtualClock()
        self.name = name
        self.plants = [PlantBoard(module=sn, seed=k, clock=self.clock, watchdog_s=1.0)
                       for k, sn in enumerate(SERIALS)]
        self.boards = [mecom_emu.MeComBoard(p, address=k + 1, faults=FaultPlan.parse(
            (faults or {}).get(k + 1, []), mecom_emu.SUPPORTED_FAULTS))
            for k, p in enumerate(self.plants)]
        self.requests: list[tuple[float, int, str]] = []  # (time, address, payload)
        for b in self.boards:
            handle = b.handle

            def logged(frame: bytes, b: mecom_emu.MeComBoard = b, handle=handle
                       ) -> mecom_emu.Out | None:
                out = handle(frame)
                if frame[1:3] == f"{b.address:02X}".encode() and b.ignored == 0:
                    self.requests.append((self.clock.now(), b.address, frame[7:-4].decode()))
                return out

            b.handle = logged  # type: ignore[method-assign]
        self.line = mecom_emu.MeComLine(self.boards)
        PEERS[name] = BoardLink(self.line, clock=self.clock)

    @property
    def port(self) -> str:
        return f"script://{self.name}"

    def outputs_live(self) -> list[bool]:
        return [p.output_on or p.applied_current() != 0.0 for p in self.plants]

    def close(self) -> None:
        PEERS.pop(self.name, None)


@pytest.fixture
def line(request: pytest.FixtureRequest) -> Iterator[Line]:
    ln = Line(f"station-{request.node.name}")
    yield ln
    ln.close()


# -- the emulated line ----------------------------------------------------------------------------
def test_line_answers_each_address_from_its_own_board_and_absent_ones_not_at_all() -> None:
    """Expected exchanges (pymeasure's habit), frames built by the driver's own encoder: a write
    to address 1 is acknowledged by board 1 alone with the request's CRC; a read of the same
    parameter at addresses 1 and 2 gives each board's own value; address 9 (no board) and the
    broadcast 255 get no reply, and the broadcast is executed by every board."""
    clock = VirtualClock()
    boards = [mecom_emu.MeComBoard(PlantBoard(module=sn, clock=clock), address=a)
              for a, sn in ((1, "SN1"), (2, "SN2"))]
    line = mecom_emu.MeComLine(boards)

    def exchange(addr: int, seq: int, payload: str) -> list[bytes]:
        return [o.data for o in line.feed(build_frame(addr, seq, payload))]

    set1 = build_frame(1, 0x10, set_payload(3000, encode_float32(30.0)))
    ack = f"!01{0x10:04X}".encode() + set1[-5:]  # an acknowledge carries the request's CRC
    assert [o.data for o in line.feed(set1)] == [ack]
    assert exchange(2, 0x11, set_payload(3000, encode_float32(20.0))) == [
        f"!02{0x11:04X}".encode() + build_frame(2, 0x11, set_payload(
            3000, encode_float32(20.0)))[-5:]]
    assert exchange(1, 0x12, read_payload(3000)) == [
        build_frame(1, 0x12, encode_float32(30.0), start="!")]
    assert exchange(2, 0x13, read_payload(3000)) == [
        build_frame(2, 0x13, encode_float32(20.0), start="!")]
    assert exchange(9, 0x14, read_payload(3000)) == []  # nobody there: silence, as RS-485
    assert exchange(255, 0x15, set_payload(3000, encode_float32(22.0))) == []
    assert [b.store[3000] for b in boards] == [22.0, 22.0]
    # each board counts (and would fault on) only the requests addressed to it
    assert [b.requests for b in boards] == [3, 3]
    with pytest.raises(ValueError, match="distinct addresses"):
        mecom_emu.MeComLine([boards[0], mecom_emu.MeComBoard(PlantBoard(clock=clock),
                                                             address=1)])


def test_drivers_at_their_addresses_share_one_port(line: Line) -> None:
    """Three drivers on one port: one open port between them, each reading its own module (the
    plants differ), the port open until the last one closes; an address nobody answers is a
    one-line DriverInitError within the driver's retries."""
    from tecctl.errors import DriverInitError
    from tecctl_drivers import serial_link

    drivers = [MeComDriver(port=line.port, address=a, clock=line.clock, sequence_start=0)
               for a in (1, 2, 3)]
    for d in drivers:
        d.open()
    assert len({id(d._ser) for d in drivers}) == 1
    assert serial_link._SHARED[line.port].users == 3
    readings = [d.read_float(OBJECT_TEMPERATURE) for d in drivers]
    truths = [p.cold_side() for p in line.plants]
    assert np.allclose(readings, truths, atol=0.02) and len(set(readings)) == 3
    drivers[0].close()
    assert drivers[1].read_float(OBJECT_TEMPERATURE) == pytest.approx(line.plants[1].cold_side(),
                                                                      abs=0.02)
    with pytest.raises(DriverInitError, match="no MeCom board answers at address 7"):
        MeComDriver(port=line.port, address=7, clock=line.clock, timeout=0.1).open()
    for d in drivers[1:]:
        d.close()
    assert line.port not in serial_link._SHARED
    assert line.outputs_live() == [False] * 3


# -- one excite, several modules ------------------------------------------------------------------
def _excite(line: Line, tmp: Path, monkeypatch: pytest.MonkeyPatch, *extra: str,
            addresses: str = "1,2,3", serials: list[str] = SERIALS):
    monkeypatch.setitem(MeComDriver.__init__.__kwdefaults__, "clock", line.clock)
    return CliRunner().invoke(app, [
        "excite", "--driver", "mecom", "--port", line.port, "--address", addresses,
        "--module", ",".join(serials), "--profile", "calibration-small", "--duration", "4",
        "--no-check", "--out", str(tmp / "runs"), "--db", str(tmp / "t.db"), "--json", *extra])


def test_one_excite_sweeps_three_modules_on_one_bus(line: Line, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    r = _excite(line, tmp_path, monkeypatch)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["command"] == "excite station" and out["complete"] and out["failed"] == 0
    assert [m["module"] for m in out["modules"]] == SERIALS
    (bus,) = out["buses"]
    # three modules' cycles (read 1000, read 1020, set 50001 each) fit 80 % of the 100 ms period
    assert bus["modules"] == SERIALS and 3 * 24.0 < bus["cycle_cost_ms"] < bus["budget_ms"] == 80
    logs = [load_log(tmp_path / "runs" / sn) for sn in SERIALS]
    for sn, lg in zip(SERIALS, logs, strict=True):
        assert lg.meta["module"] == sn and lg.meta["complete"] and lg.meta["late_samples"] == 0
        assert lg.meta["device"]["address"] == SERIALS.index(sn) + 1
        assert lg.n_samples == 40 and np.allclose(lg.data["t_s"], PERIOD * np.arange(40))
    # each log is its own module's (different plants, different responses to the same profile)
    assert not np.allclose(logs[0].data["tc_c"], logs[1].data["tc_c"])
    # the turns interleave on the bus: module j reads its temperature j/3 of a period after
    # module 0, on every cycle
    reads = {a: np.array([t for t, addr, p in line.requests
                          if addr == a and p == read_payload(OBJECT_TEMPERATURE)])
             for a in (1, 2, 3)}
    assert len(reads[1]) == len(reads[2]) == len(reads[3]) == 40
    assert np.allclose(reads[2] - reads[1], PERIOD / 3) and np.allclose(
        reads[3] - reads[1], 2 * PERIOD / 3)
    assert np.allclose(np.diff(reads[1]), PERIOD)
    assert line.outputs_live() == [False] * 3
    with CalibrationDB(tmp_path / "t.db") as db:  # one record entry per module
        runs = db.runs(kind="excite")
    assert sorted(r["serial"] for r in runs) == SERIALS
    assert all(r["status"] == "ok" for r in runs)


def test_a_module_whose_link_fails_mid_run_stops_alone_with_its_output_off(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> None:
    """Board 2 stops answering at its 60th request (its replies lost; it still executes what
    it hears, as a board whose transmitter died): module 2's sweep fails after its retries, its
    output is turned off at once (the off command reaches the board), its log is kept marked
    incomplete; modules 1 and 3 complete; the exit is the driver fault's (3), one error line."""
    line = Line(f"station-fail-{request.node.name}", faults={2: ["drop@60+"]})
    try:
        r = _excite(line, tmp_path, monkeypatch)
        assert r.exit_code == 3, r.output
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and "1 of 3 modules failed: SN7102: DriverTimeout" in errors[0]
        out = json.loads(r.stdout)
        assert [m["complete"] for m in out["modules"]] == [True, False, True]
        bad = load_log(tmp_path / "runs" / "SN7102", allow_incomplete=True)
        assert not bad.meta["complete"] and "DriverTimeout" in bad.meta["end_reason"]
        assert 0 < bad.n_samples < 40
        # on a shared line a request waits one module's turn (a third of the period): the dead
        # module held its neighbours up by its three tries and the off command (~0.17 s), so
        # each took at most a sample or two late (within the sweep's allowance; such a row
        # is one a fit refuses: what a dead neighbour costs on a shared RS-485 line)
        for sn in (SERIALS[0], SERIALS[2]):
            lg = load_log(tmp_path / "runs" / sn)
            assert lg.meta["complete"] and lg.meta["late_samples"] <= 2, lg.meta["late_samples"]
        # the failed module's output went off when it failed, not at the end: the board heard
        # the off command right after its last answered request
        assert line.boards[1].store[2010] == 0
        assert line.outputs_live() == [False] * 3
        with CalibrationDB(tmp_path / "t.db") as db:
            status = {r["serial"]: r["status"] for r in db.runs(kind="excite")}
        assert status == {"SN7101": "ok", "SN7102": "failed", "SN7103": "ok"}
    finally:
        line.close()


def test_a_limit_trip_stops_that_module_alone(tmp_path: Path,
                                             request: pytest.FixtureRequest) -> None:
    """Through the library: board 3's sensor reads out of range from its 50th request; the Tc
    window trips module 3 alone (output off at once), the others complete, and the call ends
    with ModulesFailed at the safety trip's exit code (4)."""
    from tecctl.station_sweep import ModulesFailed, sweep_station

    line = Line(f"station-trip-{request.node.name}", faults={3: ["range@50"]})
    try:
        with pytest.raises(ModulesFailed, match="SN7103: limit trip") as failed:
            sweep_station(_specs(line), "calibration-small", tmp_path / "a", duration=4,
                          check=False, record=None, say=lambda _: None)
        assert failed.value.exit_code == 4
        assert [m.complete for m in failed.value.summary.modules] == [True, True, False]
        assert line.outputs_live() == [False] * 3
    finally:
        line.close()


def _specs(line: Line) -> list:
    from tecctl import api

    return [api.driver("mecom", module=sn, port=line.port, address=k + 1, clock=line.clock)
            for k, sn in enumerate(SERIALS)]


def test_station_interrupt_disables_every_output(tmp_path: Path,
                                                 request: pytest.FixtureRequest) -> None:
    """Ctrl-C (raised inside module 2's progress) ends the whole station: every log kept,
    incomplete with the interrupt's reason, every output off, the KeyboardInterrupt raised."""
    from tecctl.station_sweep import sweep_station

    line = Line(f"station-int-{request.node.name}")
    try:
        specs = _specs(line)
        live_at_interrupt: list[list[bool]] = []

        def interrupt(serial: str, n: int, total: int, s: object, i: float) -> None:
            if serial == SERIALS[1] and n >= 50:
                live_at_interrupt.append(line.outputs_live())
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            sweep_station(specs, "calibration-small", tmp_path / "b", duration=8, check=False,
                          record=None, progress=interrupt, say=lambda _: None)
        assert live_at_interrupt and any(live_at_interrupt[0])  # they were driving
        assert line.outputs_live() == [False] * 3
        for sn in SERIALS:
            lg = load_log(tmp_path / "b" / sn, allow_incomplete=True)
            assert not lg.meta["complete"] and "interrupted" in lg.meta["end_reason"]
    finally:
        line.close()


def test_sim_station_is_deterministic_and_each_module_its_own(tmp_path: Path) -> None:
    """Simulated modules have no link to share: each is a bus of its own, run at the same time
    (one thread each, each on its own virtual clock); the same command writes the same logs."""
    def run(out: Path) -> list[bytes]:
        r = CliRunner().invoke(app, ["excite", "--module", ",".join(SERIALS), "--profile",
                                     "calibration-small", "--duration", "6", "--out", str(out),
                                     "--db", "none", "--json"])
        assert r.exit_code == 0, r.output
        assert len(json.loads(r.stdout)["buses"]) == 3
        return [(out / sn / "samples.csv").read_bytes() for sn in SERIALS]

    a, b = run(tmp_path / "a"), run(tmp_path / "b")
    assert a == b and len(set(a)) == 3


def test_station_options_that_do_not_add_up(tmp_path: Path) -> None:
    cases = {
        ("--port", "p", "--address", "1,2,3,4", "--module", "A1,A2,A3,A4"):
            "put at most 3 modules on one port",
        ("--port", "p", "--address", "1,2", "--module", "A1,A2,A3"): "2 modules on the ports",
        ("--port", "p", "--address", "1,1", "--module", "A1,A2"): "appears twice",
        ("--port", "p", "--address", "1,x", "--module", "A1,A2"): "addresses are integers",
        ("--port", "p", "--port", "q", "--address", "1", "--address", "2", "--address", "3",
         "--module", "A1,A2"): "3 --address lists for 2 --port",
    }
    for argv, message in cases.items():
        r = CliRunner().invoke(app, ["excite", "--driver", "mecom", "--profile", "line", *argv,
                                     "--out", str(tmp_path / "x"), "--db", "none"])
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
        assert r.exit_code == 2 and len(errors) == 1 and message in errors[0], (argv, r.output)
        assert not (tmp_path / "x").exists()


def test_station_targets_name_the_modules_port_by_port() -> None:
    from tecctl.commands.excite import station_targets

    # one port, no list: the single sweep as before
    assert station_targets(["p"], ["4"], ["A"]) == [("p", 4, "A")]
    assert station_targets(None, None, None) == [(None, None, None)]
    # the i-th --address list is the i-th port's; one list: the same on every port
    assert station_targets(["p", "q"], ["1,2", "5"], ["A", "B", "C"]) == [
        ("p", 1, "A"), ("p", 2, "B"), ("q", 5, "C")]
    assert station_targets(["p", "q"], ["1,2"], ["A", "B", "C", "D"]) == [
        ("p", 1, "A"), ("p", 2, "B"), ("q", 1, "C"), ("q", 2, "D")]
    # no --address: one module a port; no port (the simulator): one module each
    assert station_targets(["p", "q"], None, ["A", "B"]) == [("p", None, "A"),
                                                              ("q", None, "B")]
    assert station_targets(None, None, ["A", "B"]) == [(None, None, "A"), (None, None, "B")]
