"""CAN profile: the DBC states ids, resolutions and ranges; the emulator's hand-written bit
layout agrees with cantools' reading of the DBC; a scripted (command, reply) session on a
python-can virtual bus; staleness, the rolling counter and the watchdog. Everything runs on a
virtual clock through the ``tecctl-clocked`` interface (:mod:`virtual_boards`): no threads, no
waits."""

from __future__ import annotations

import itertools
import math
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from virtual_boards import CAN_LINKS, CLOCKED_INTERFACE, CanLink, rig

from tecctl.clock import VirtualClock
from tecctl.errors import DeviceError, DriverInitError, DriverTimeout, LimitTrip
from tecctl_drivers.base import Limits
from tecctl_drivers.can_driver import CanDriver, dbc_path, load_database
from tecctl_drivers.emulators.board import PlantBoard
from tecctl_drivers.emulators.can_emu import CanBoard, decode_command, encode_status

_names = (f"tecctl-test-can-{k}" for k in itertools.count())


@pytest.fixture
def channel() -> str:
    return next(_names)


@pytest.fixture(scope="module")
def db() -> Any:
    return load_database()


def test_dbc_states_ids_resolutions_ranges_and_watchdog(db: Any) -> None:
    cmd, status = db.get_message_by_name("TEC_Command"), db.get_message_by_name("TEC_Status")
    assert (cmd.frame_id, status.frame_id) == (0x201, 0x181)
    sig = {s.name: s for s in status.signals}
    assert sig["ColdSideTemp"].scale == 0.001
    assert (sig["ColdSideTemp"].minimum, sig["ColdSideTemp"].maximum) == (-50, 130)
    assert {"SinkTemp", "ActualCurrent", "ActualVoltage", "OutputOn", "WatchdogTrip",
            "SensorFault", "ErrorCode", "Counter"} <= set(sig)
    assert {s.name for s in cmd.signals} >= {"CurrentSetpoint", "CurrentLimit", "OutputEnable",
                                             "Counter"}
    assert status.cycle_time == 10
    text = dbc_path().read_text()
    assert "Watchdog" in text and "500 ms" in text


@settings(max_examples=200, deadline=None)
@given(st.floats(-50, 130), st.floats(-40, 100), st.floats(-4, 4), st.floats(-10, 10),
       st.booleans(), st.booleans(), st.integers(0, 15), st.integers(0, 15))
def test_emulator_layout_agrees_with_the_dbc(tc: float, sink: float, i: float, v: float,
                                             on: bool, wd: bool, err: int, ctr: int) -> None:
    db = load_database()
    data = encode_status(tc, sink, i, v, on, wd, False, False, err, ctr)
    d = db.get_message_by_name("TEC_Status").decode(data, decode_choices=False)
    assert d["ColdSideTemp"] == pytest.approx(tc, abs=0.0006)
    assert d["SinkTemp"] == pytest.approx(sink, abs=0.051)
    assert d["ActualCurrent"] == pytest.approx(i, abs=0.0006)
    assert d["ActualVoltage"] == pytest.approx(v, abs=0.011)
    assert (d["OutputOn"], d["WatchdogTrip"], d["ErrorCode"], d["Counter"]) == (on, wd, err, ctr)


@settings(max_examples=200, deadline=None)
@given(st.floats(-4, 4), st.floats(0, 4), st.booleans(), st.integers(0, 15))
def test_command_layout_agrees_with_the_dbc(sp: float, lim: float, en: bool, ctr: int) -> None:
    db = load_database()
    data = db.get_message_by_name("TEC_Command").encode(
        {"CurrentSetpoint": round(sp, 3), "CurrentLimit": round(lim, 3), "OutputEnable": int(en),
         "ClearFault": 0, "Counter": ctr})
    c = decode_command(data)
    assert c["setpoint"] == pytest.approx(round(sp, 3), abs=1e-9)
    assert c["limit"] == pytest.approx(round(lim, 3), abs=1e-9)
    assert (c["enable"], c["counter"]) == (float(en), float(ctr))


# -- scripted session -----------------------------------------------------------------------
class ScriptedPeer:
    """Plays the board: each expected command (signals, checked) is answered by one status
    frame. It sends nothing unasked, and runs whenever the host's clocked bus does."""

    next_status_due = math.inf

    def __init__(self, channel: str, pairs: list[tuple[dict[str, float], dict[str, float]]],
                 db: Any, clock: VirtualClock) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.pairs, self.used, self.errors = pairs, 0, []  # type: ignore[var-annotated]
        self.cmd, self.status = (db.get_message_by_name(n) for n in ("TEC_Command", "TEC_Status"))
        self.counter = 0
        CAN_LINKS[channel] = CanLink(self, clock, VirtualClock())  # type: ignore[arg-type]

    def poll(self) -> None:
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            if self.used >= len(self.pairs):
                self.errors.append(f"unexpected extra command {self.cmd.decode(msg.data)}")
                continue
            want, reply = self.pairs[self.used]
            got = self.cmd.decode(msg.data)
            if msg.arbitration_id != 0x201 or any(got[k] != pytest.approx(v)
                                                  for k, v in want.items()):
                self.errors.append(f"command {self.used}: {got} (id {msg.arbitration_id:#x}), "
                                   f"expected {want}")
                continue
            self.counter = (self.counter + 1) & 0xF
            base = {"ColdSideTemp": 25.0, "SinkTemp": 25.0, "ActualCurrent": 0.0,
                    "ActualVoltage": 0.0, "OutputOn": 0, "WatchdogTrip": 0, "SensorFault": 0,
                    "OverTemp": 0, "ErrorCode": 0}
            data = self.status.encode({**base, **reply, "Counter": self.counter})
            self.bus.send(can.Message(arbitration_id=0x181, data=data, is_extended_id=False))
            self.used += 1

    def close(self) -> None:
        self.bus.shutdown()

    def assert_done(self) -> None:
        assert not self.errors, self.errors
        assert self.used == len(self.pairs), f"{len(self.pairs) - self.used} pairs left unused"


def test_scripted_session(channel: str, db: Any) -> None:
    pairs = [
        ({"OutputEnable": 0, "CurrentSetpoint": 0.0, "Counter": 1}, {}),          # open
        ({"CurrentLimit": 1.2, "Counter": 2}, {}),                                 # limit
        ({"OutputEnable": 1, "Counter": 3}, {"OutputOn": 1, "ColdSideTemp": 24.5}),
        ({"CurrentSetpoint": 0.75, "OutputEnable": 1, "Counter": 4},
         {"OutputOn": 1, "ActualCurrent": 0.75, "ColdSideTemp": 24.75}),
        ({"CurrentSetpoint": 0.0, "Counter": 5}, {}),                              # close
        ({"OutputEnable": 0, "Counter": 6}, {}),
    ]
    clock = VirtualClock()
    peer = ScriptedPeer(channel, pairs, db, clock)
    try:
        d = CanDriver(interface=CLOCKED_INTERFACE, channel=channel, timeout=0.5, clock=clock,
                      limits=Limits(current_a=1.2))
        with d:
            d.enable_output()
            assert peer.used == 3
            assert d.read().tc == pytest.approx(24.5)
            d.set_current(0.75)
            s = d.read()
            assert (s.tc, s.current) == (pytest.approx(24.75), pytest.approx(0.75))
        peer.assert_done()
        assert clock.now() == 0.0  # every status came at once: nothing waited
    finally:
        peer.close()


def test_no_board_is_an_init_error(channel: str, db: Any) -> None:
    clock = VirtualClock()
    nobody = ScriptedPeer(channel, [], db, clock)  # hears the commands, never answers
    try:
        d = CanDriver(interface=CLOCKED_INTERFACE, channel=channel, timeout=0.05, clock=clock)
        with pytest.raises(DriverInitError, match="no status frame"):
            d.open()
        assert clock.now() == pytest.approx(0.05)
    finally:
        nobody.close()


# -- against the emulator -------------------------------------------------------------------
def test_driver_against_emulator() -> None:
    with rig("can", module="SN0003", watchdog=0.3) as r:
        d = r.driver(timeout=0.2)
        with d:
            d.enable_output()
            d.set_current(0.5)
            r.settle(0.05)
            s = d.read()
            assert s.current == pytest.approx(0.5, abs=0.002)
            assert s.extra["output_on"] == 1.0
            assert r.plant.output_on
        assert not r.output_live() and r.plant.watchdog_trips == 0  # the host turned it off


@pytest.mark.parametrize(("fault", "error"), [("stuck@3", DriverTimeout),
                                               ("disconnect@3", DriverTimeout),
                                               ("error2@3", DeviceError), ("nan@3", LimitTrip)])
def test_faults_raise_typed_errors(fault: str, error: type[Exception]) -> None:
    with rig("can", faults=[fault]) as r:
        d = r.driver(timeout=0.1)
        with pytest.raises(error), d:
            d.enable_output()
            for _ in range(50):
                d.read()
                r.clock.advance(0.01)
        assert not d.is_open
        assert r.board.faults.fired and r.board.faults.requests >= 3
        assert r.clock.now() < 0.1 + 0.2  # it failed at the fault, not at the end of the loop


def test_watchdog_on_an_injected_clock(channel: str) -> None:
    """No sleeps: the board is polled by hand on a virtual clock."""
    clock = VirtualClock()
    bus, host = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    board = CanBoard(bus, PlantBoard(clock=clock, watchdog_s=0.5))
    db = load_database()
    cmd = db.get_message_by_name("TEC_Command")

    def send(enable: int, ctr: int) -> None:
        host.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=cmd.encode(
            {"CurrentSetpoint": 0.5, "CurrentLimit": 1.0, "OutputEnable": enable,
             "ClearFault": 0, "Counter": ctr})))

    send(1, 1)
    board.poll()
    assert board.board.output_on
    for _ in range(4):  # a repeated counter does not feed the watchdog
        clock.advance(0.2)
        send(1, 1)
        board.poll()
    assert not board.board.output_on and board.watchdog_latched
    send(1, 2)
    board.poll()
    assert not board.board.output_on  # latched until OutputEnable 0 then 1
    send(0, 3)
    send(1, 4)
    board.poll()
    assert board.board.output_on
    bus.shutdown()
    host.shutdown()


def test_a_read_takes_the_newest_status_past_other_nodes_frames(
        channel: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Another node's frames (or, on udp_multicast, the echo of our own commands) between the
    status frames: a read still drains the whole queue and returns the newest status. The
    driver used to hand python-can a software filter, whose ``recv(timeout=0)`` returns None
    at the first frame it drops, and so read a status one read period old."""
    peer = can.Bus(interface="virtual", channel=channel)
    counter = itertools.count(1)

    def status(tc: float) -> can.Message:
        return can.Message(arbitration_id=0x181, is_extended_id=False,
                           data=encode_status(tc, 25.0, 0.0, 0.0, False, False, False, False, 0,
                                              next(counter) & 0xF))

    opened = can.Bus

    def bus(**kwargs: Any) -> Any:  # the driver's bus, with its first status waiting
        b = opened(**kwargs)
        peer.send(status(25.0))
        return b

    monkeypatch.setattr(can, "Bus", bus)
    d = CanDriver(interface="virtual", channel=channel)
    try:
        with d:
            for k in range(1, 6):
                peer.send(can.Message(arbitration_id=0x202, data=bytes(8), is_extended_id=False))
                peer.send(status(25.0 + 0.1 * k))
            assert d.read().tc == pytest.approx(25.5, abs=1e-3)
            assert d.stats["status_frames"] == 6
    finally:
        peer.shutdown()


def test_a_status_is_dated_by_its_reception_timestamp(channel: str) -> None:
    """A status drained late is dated when it arrived (the interface's timestamp, moved onto
    the driver's clock); one whose timestamp the driver cannot relate to its clock (none, or
    an adapter's free-running hardware clock) is dated when drained."""
    clock = VirtualClock(100.0)
    d = CanDriver(interface="virtual", channel=channel, clock=clock)
    d._bus = type("Bus", (), {"timestamp_clock": staticmethod(lambda: 5000.0)})()
    msg = can.Message(arbitration_id=0x181, timestamp=4999.96)
    assert d._received_at(msg) == pytest.approx(100.0 - 0.04)
    for stamp in (0.0, 12.5):  # no timestamp; one on another clock (~5,000 s off)
        assert d._received_at(can.Message(arbitration_id=0x181, timestamp=stamp)) == 100.0
