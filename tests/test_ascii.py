"""ASCII (Arroyo-style) driver: scripted (command, reply) protocol tests over a ``script://``
pyserial URL handler, the table as data, resynchronisation after lost replies, the driver against
the emulator on an injected clock, and hypothesis fuzzing of the reply parsers."""

from __future__ import annotations

import math
from typing import Any

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st
from scripted_port import PEERS, BoardLink, Script

from tecctl.clock import VirtualClock
from tecctl.errors import ConfigError, DeviceError, DriverTimeout
from tecctl_drivers import ascii as ascii_drv
from tecctl_drivers.base import Limits
from tecctl_drivers.emulators.ascii_emu import ArroyoBoard
from tecctl_drivers.emulators.board import FaultPlan, PlantBoard

IDN = b"Arroyo Instruments,5305 TECSource,SN1,1.0\r\n"


OPEN = [(b"*IDN?\n", IDN), (b"*CLS\n", None), (b"TEC:OUT 0\n", None), (b"TEC:MODE:ITE\n", None),
        (b"TEC:ITE 0.0000\n", None), (b"ERR?\n", b"0\r\n"),
        (b"TEC:LIM:ITE 1.500\n", None), (b"ERR?\n", b"0\r\n")]


def scripted(name: str, pairs: list[tuple[bytes, bytes | None]], **kw: Any) -> tuple[Script, Any]:
    clock = VirtualClock()  # a lost reply times out in virtual time
    s = Script(pairs, clock)
    PEERS[name] = s
    return s, ascii_drv.AsciiDriver(port=f"script://{name}", timeout=0.05, clock=clock,
                                    limits=Limits(current_a=1.5), **kw)


def test_scripted_session() -> None:
    s, d = scripted("session", [*OPEN,
        (b"TEC:OUT 1\n", None),
        (b"TEC:T?\n", b"25.1234\r\n"), (b"TEC:ITE?\n", b"0.5000\r\n"),
        (b"TEC:ITE 0.2500\n", None),
        (b"TEC:ITE 0.0000\n", None), (b"TEC:OUT 0\n", None)])
    with d:
        assert d.identification.startswith("Arroyo")
        assert d.baud == 38400
        d.enable_output()
        sample = d.read()
        assert (sample.tc, sample.current) == (25.1234, 0.5)
        d.set_current(0.25)
    s.assert_done()


def test_scripted_lost_reply_resyncs_then_retries() -> None:
    s, d = scripted("resync", [*OPEN,
        (b"TEC:T?\n", None),
        (b"*IDN?\n", b"25.0000\r\n" + IDN),  # a late reply, then the identification
        (b"ERR?\n", b"0\r\n"),
        (b"TEC:T?\n", b"25.5000\r\n")])
    d.open()
    assert d._query("TEC:T?", ascii_drv.parse_number) == 25.5
    assert d.stats["resyncs"] == 1
    d._open = False
    s.assert_done()


def test_scripted_failed_query_reports_the_queued_device_error() -> None:
    s, d = scripted("deverr", [*OPEN,
        (b"TEC:T?\n", None), (b"*IDN?\n", IDN), (b"ERR?\n", b"105\r\n")])
    d.open()
    with pytest.raises(DeviceError) as exc:
        d.read()
    assert (exc.value.code, exc.value.meaning) == (105, "temperature sensor open or shorted")
    d._open = False
    s.assert_done()


def test_scripted_garbage_then_timeout() -> None:
    pairs = [*OPEN, (b"TEC:T?\n", b"2#.5\r\n")]
    for _ in range(2):
        pairs += [(b"*IDN?\n", IDN), (b"ERR?\n", b"0\r\n"), (b"TEC:T?\n", None)]
    s, d = scripted("garbage", pairs)
    d.open()
    with pytest.raises(DriverTimeout, match="after 3 tries"):
        d.read()
    d._open = False
    s.assert_done()


def test_a_similar_board_is_a_new_table_not_new_code() -> None:
    table = {"name": "other", "baud": 9600, "terminator": "\r\n",
             "commands": {"identify": "ID?", "current_mode": "MODE CC",
                          "set_current": "I {amps:.3f}", "read_temperature": "T?",
                          "read_current": "I?", "output": "OUT{on}", "current_limit": "ILIM {amps}"}}
    s, d = scripted("other", [
        (b"ID?\r\n", b"OTHER TEC 1\n"), (b"OUT0\r\n", None), (b"MODE CC\r\n", None),
        (b"I 0.000\r\n", None), (b"ILIM 1.5\r\n", None), (b"OUT1\r\n", None),
        (b"T?\r\n", b"30.0\n"), (b"I?\r\n", b"-0.1\n"), (b"I 0.000\r\n", None),
        (b"OUT0\r\n", None)], table=table)
    with d:
        assert d.baud == 9600
        d.enable_output()
        assert d.read().tc == 30.0
    s.assert_done()


def test_table_validation() -> None:
    with pytest.raises(ConfigError, match="lacks"):
        ascii_drv.load_table({"commands": {"identify": "*IDN?"}})
    with pytest.raises(ConfigError):
        ascii_drv.load_table("no-such-table")
    assert ascii_drv.load_table("arroyo")["errors"][102] == "parameter out of range"


def test_driver_against_emulator_on_injected_clock() -> None:
    clock = VirtualClock()
    board = PlantBoard(module="SN0002", clock=clock, noise=False)
    PEERS["emu"] = BoardLink(ArroyoBoard(board))
    d = ascii_drv.AsciiDriver(port="script://emu", clock=clock, limits=Limits(current_a=1.0))
    with d:
        d.enable_output()
        t0 = d.read().tc
        d.set_current(-1.0)  # negative cools
        for _ in range(40):  # a host polling at 2 Hz keeps the board's watchdog fed
            clock.advance(0.5)
            s = d.read()
        assert s.current == pytest.approx(-1.0)
        assert s.tc < t0 - 0.5
    assert not board.output_on


def test_emulator_queues_errors_for_bad_commands() -> None:
    emu = ArroyoBoard(PlantBoard(clock=VirtualClock()))
    outs = emu.feed(b"TEC:ITE 0.5\nBOGUS\nTEC:ITE 99\nERR?\nERR?\nERR?\nERR?\n")
    assert [o.data for o in outs] == [b"103\r\n", b"101\r\n", b"102\r\n", b"0\r\n"]


def test_emulator_error_fault_swallows_the_query() -> None:
    emu = ArroyoBoard(PlantBoard(clock=VirtualClock()), faults=FaultPlan.parse(["error104@1"]))
    assert emu.feed(b"TEC:T?\n") == []
    assert [o.data for o in emu.feed(b"ERR?\n")] == [b"104\r\n"]


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=30))
def test_fuzz_number_parser_takes_exactly_plain_numbers(text: str) -> None:
    """Whatever it accepts is one plain decimal number (no ``1_0``, ``0x1``, ``infinity``, or
    junk around it) and reads as Python reads it; everything else is a ReplyError."""
    try:
        v = ascii_drv.parse_number(text)
    except ascii_drv.ReplyError:
        core = text.strip()
        assert not (core and set(core) <= set("0123456789") and len(core) < 20)
        return
    core = text.strip()
    assert "_" not in core and "x" not in core.lower() and "infinity" not in core.lower()
    want = float(core)
    assert v == want or (math.isnan(v) and math.isnan(want))


@given(st.floats(allow_nan=False, allow_infinity=True), st.sampled_from(["{:.4f}", "{!r}", "{:e}",
                                                                         "{:+.3f}", "{:g}"]))
def test_number_parser_reads_what_a_board_prints(x: float, fmt: str) -> None:
    text = fmt.format(x)
    assert ascii_drv.parse_number(f" {text}\r") == float(text)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=80))
def test_fuzz_reply_lines_never_crash_the_driver(data: bytes) -> None:
    """Any bytes: a value comes only from a complete first line that is a number; anything
    else is a ReplyError or a timeout."""
    clock = VirtualClock()
    PEERS["fuzz"] = Script([(b"TEC:T?\n", data)], clock)
    d = ascii_drv.AsciiDriver(port="script://fuzz", timeout=0.001, retries=0, clock=clock)
    d._ser = serial.serial_for_url("script://fuzz", timeout=0.001)
    try:
        v = d._query("TEC:T?", ascii_drv.parse_number)
    except (ascii_drv.ReplyError, DriverTimeout):
        return
    line, sep, _ = data.partition(b"\n")
    assert sep and len(line) <= ascii_drv.MAX_LINE
    want = float(line.decode("ascii").strip())
    assert v == want or (math.isnan(v) and math.isnan(want))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=60))
def test_fuzz_emulator_parser_never_crashes(data: bytes) -> None:
    ArroyoBoard(PlantBoard(clock=VirtualClock())).feed(data + b"\n")
