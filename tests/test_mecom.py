"""MeCom: the golden frames of mecom.md as fixtures, scripted (command, reply) protocol tests
(pymeasure ``expected_protocol`` style, over a pyserial URL handler ``script://``), the driver
against the emulator with an injected clock, and hypothesis fuzzing of the reply parser."""

from __future__ import annotations

import binascii
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scripted_port import PEERS, BoardLink, Script

from tecctl.clock import VirtualClock
from tecctl.errors import DeviceError, DriverInitError, DriverOperationError, DriverTimeout
from tecctl_drivers import mecom
from tecctl_drivers.base import Limits
from tecctl_drivers.emulators.board import FaultPlan, PlantBoard
from tecctl_drivers.emulators.mecom_emu import MeComBoard, crc

# -- golden frames (mecom.md) -------------------------------------------------------------------
GOLDEN_REQUESTS = [
    (b"#0015AA?IF62AE\r", 0x15AA, "?IF"),
    (b"#0015AB?VR03E801C21A\r", 0x15AB, mecom.read_payload(1000)),
    (b"#0015AEVS07DA01000000028F97\r", 0x15AE, mecom.set_payload(2010, mecom.encode_int32(2))),
    (b"#0015B0VS0BB80141AE0000C482\r", 0x15B0,
     mecom.set_payload(3000, mecom.encode_float32(21.75))),
]
GOLDEN_VALUE = b"!0015AB41C8000023C5\r"
GOLDEN_ACK = b"!0015AE8F97\r"
GOLDEN_ERROR = b"!0015AE+051543\r"


def xmodem(data: bytes) -> int:
    """A third CRC implementation (the stdlib's), for the tests."""
    return binascii.crc_hqx(data, 0)


def req(seq: int, payload: str, address: int = 0) -> bytes:
    body = f"#{address:02X}{seq:04X}{payload}".encode()
    return body + f"{xmodem(body):04X}\r".encode()


def value(seq: int, hex8: str, address: int = 0) -> bytes:
    body = f"!{address:02X}{seq:04X}{hex8}".encode()
    return body + f"{xmodem(body):04X}\r".encode()


def ack(request: bytes) -> bytes:
    return request[:7].replace(b"#", b"!") + request[-5:]


@pytest.mark.parametrize(("frame", "seq", "payload"), GOLDEN_REQUESTS)
def test_golden_requests_encode(frame: bytes, seq: int, payload: str) -> None:
    assert mecom.build_frame(0, seq, payload) == frame
    assert req(seq, payload) == frame


@pytest.mark.parametrize("frame", [f for f, _, _ in GOLDEN_REQUESTS]
                         + [GOLDEN_VALUE, GOLDEN_ERROR])
def test_golden_crcs_check_in_all_three_implementations(frame: bytes) -> None:
    body, want = frame[:-5], int(frame[-5:-1], 16)
    assert mecom.crc16_xmodem(body) == crc(body) == xmodem(body) == want


def test_golden_replies_decode() -> None:
    assert mecom.decode_float32(mecom.parse_reply(GOLDEN_VALUE, 0, 0x15AB, 0, "value")) == 25.0
    assert mecom.parse_reply(GOLDEN_ACK, 0, 0x15AE, 0x8F97, "ack") == ""
    with pytest.raises(DeviceError) as exc:
        mecom.parse_reply(GOLDEN_ERROR, 0, 0x15AE, 0x8F97, "ack")
    assert (exc.value.code, exc.value.meaning) == (5, "parameter not available")


def test_value_encodings() -> None:
    assert mecom.encode_float32(21.75) == "41AE0000"
    assert mecom.decode_float32("41AE0000") == 21.75
    assert mecom.encode_int32(-2) == "FFFFFFFE"
    assert mecom.decode_int32("FFFFFFFE") == -2
    assert mecom.decode_int32(mecom.encode_int32(2**31 - 1)) == 2**31 - 1


def test_ack_must_carry_the_request_crc() -> None:
    with pytest.raises(mecom.FrameError):
        mecom.parse_reply(GOLDEN_ACK, 0, 0x15AE, 0x1234, "ack")


def test_wrong_sequence_is_stale_and_wrong_address_rejected() -> None:
    with pytest.raises(mecom.StaleReply):
        mecom.parse_reply(GOLDEN_VALUE, 0, 0x15AC, 0, "value")
    with pytest.raises(mecom.FrameError):
        mecom.parse_reply(GOLDEN_VALUE, 1, 0x15AB, 0, "value")


# -- the emulator answers to the character --------------------------------------------------
@pytest.fixture
def emu() -> MeComBoard:
    return MeComBoard(PlantBoard(clock=VirtualClock(), noise=False))


def test_emulator_ack_is_the_golden_ack(emu: MeComBoard) -> None:
    (out,) = emu.feed(GOLDEN_REQUESTS[2][0])
    assert out.data == GOLDEN_ACK


def test_emulator_value_and_error_replies_are_golden(emu: MeComBoard) -> None:
    emu.feed(req(0x0001, mecom.set_payload(3000, mecom.encode_float32(25.0))))
    (out,) = emu.feed(req(0x15AB, mecom.read_payload(1010)))  # target temperature: 25.0
    assert out.data == GOLDEN_VALUE
    (out,) = emu.feed(req(0x15AE, mecom.read_payload(0x1234)))
    assert out.data == GOLDEN_ERROR


def test_emulator_identification_is_20_characters(emu: MeComBoard) -> None:
    (out,) = emu.feed(GOLDEN_REQUESTS[0][0])
    assert len(out.data) == 1 + 2 + 4 + 20 + 4 + 1
    assert out.data.startswith(b"!0015AA") and out.data.endswith(b"\r")
    assert xmodem(out.data[:-5]) == int(out.data[-5:-1], 16)


@pytest.mark.parametrize(("payload", "code"), [
    ("XX", 1), ("?VR03E8", 4), (mecom.read_payload(9999), 5),
    (mecom.set_payload(1000, "00000000"), 6), (mecom.set_payload(2010, "00000009"), 7),
    (mecom.read_payload(1000, instance=2), 8),
])
def test_emulator_error_codes(emu: MeComBoard, payload: str, code: int) -> None:
    (out,) = emu.feed(req(7, payload))
    with pytest.raises(DeviceError) as exc:
        mecom.parse_reply(out.data, 0, 7, 0, "value")
    assert exc.value.code == code


def test_emulator_ignores_bad_crc_other_address_and_broadcast(emu: MeComBoard) -> None:
    good = req(3, "?IF")
    assert emu.feed(good[:-3] + b"00\r") == []
    assert emu.feed(req(3, "?IF", address=5)) == []
    assert emu.feed(req(3, mecom.set_payload(2010, "00000001"), address=255)) == []
    assert emu.board.output_on  # the broadcast was executed


# -- scripted protocol tests (script:// is registered in conftest) ----------------------------
def ident(seq: int) -> bytes:
    return value(seq, "TEC-1091 scripted   ")


def open_script(seq: int = 0x15AA) -> list[tuple[bytes, bytes | None]]:
    """What open() must send: ?IF, status, output off, live input, live enable, 0 A, limit."""
    out: list[tuple[bytes, bytes | None]] = []
    out.append((req(seq, "?IF"), ident(seq)))
    out.append((req(seq + 1, "?VR006801"), value(seq + 1, "00000001")))
    for k, payload in enumerate(["VS07DA0100000000", "VS07D00100000001", "VSC3500100000001",
                                 "VSC3510100000000", "VS07EE013FC00000"]):
        r = req(seq + 2 + k, payload)
        out.append((r, ack(r)))
    return out


def scripted(name: str, pairs: list[tuple[bytes, bytes | None]], **kw: Any) -> tuple[Script, Any]:
    clock = VirtualClock()  # a lost reply times out in virtual time
    s = Script(pairs, clock)
    PEERS[name] = s
    d = mecom.MeComDriver(port=f"script://{name}", sequence_start=0x15AA, timeout=0.05,
                          limits=Limits(current_a=1.5), clock=clock, **kw)
    return s, d


def test_scripted_session() -> None:
    seq = 0x15AA + 7
    enable, setc = req(seq, "VS07DA0100000001"), req(seq + 3, "VSC351013E800000")
    zero, off = req(seq + 4, "VSC3510100000000"), req(seq + 5, "VS07DA0100000000")
    s, d = scripted("session", [*open_script(),
        (enable, ack(enable)),
        (req(seq + 1, "?VR03E801"), value(seq + 1, "41C80000")),  # 25.0 °C
        (req(seq + 2, "?VR03FC01"), value(seq + 2, "3F000000")),  # 0.5 A
        (setc, ack(setc)),
        (zero, ack(zero)), (off, ack(off)),
    ])
    with d:
        assert d.identification == "TEC-1091 scripted"
        d.enable_output()
        sample = d.read()
        assert (sample.tc, sample.current) == (25.0, 0.5)
        d.set_current(0.25)
    s.assert_done()


def test_scripted_bad_crc_and_lost_reply_are_retried_with_fresh_sequence() -> None:
    seq = 0x15AA + 7
    r0, r1, r2 = (req(seq + k, "?VR03E801") for k in range(3))
    bad = value(seq, "41C80000")[:-3] + b"00\r"
    s, d = scripted("retry", [*open_script(), (r0, bad), (r1, None), (r2, value(seq + 2, "41C80000"))])
    d.open()
    assert d.read_float(1000) == 25.0
    assert d.stats["retried"] == 2
    d._open = False  # skip the close sequence; this script ends here
    s.assert_done()


def test_scripted_stale_reply_is_discarded() -> None:
    seq = 0x15AA + 7
    r0 = req(seq, "?VR03E801")
    s, d = scripted("stale", [*open_script(), (r0, value(seq - 1, "00000000") + value(seq, "41C80000"))])
    d.open()
    assert d.read_float(1000) == 25.0
    assert d.stats["stale_replies"] == 1
    d._open = False
    s.assert_done()


def test_scripted_device_error_raises_typed_error_without_retry() -> None:
    seq = 0x15AA + 7
    r0 = req(seq, "VSC351013E800000")
    s, d = scripted("deverr", [*open_script(), (r0, value(seq, "+07"))])
    d.open()
    with pytest.raises(DeviceError) as exc:
        d.set_current(0.25)
    assert (exc.value.code, exc.value.meaning) == (7, "value out of range")
    d._open = False
    s.assert_done()


def test_scripted_busy_is_retried() -> None:
    seq = 0x15AA + 7
    r0, r1 = req(seq, "?VR03E801"), req(seq + 1, "?VR03E801")
    s, d = scripted("busy", [*open_script(), (r0, value(seq, "+02")), (r1, value(seq + 1, "41C80000"))])
    d.open()
    assert d.read_float(1000) == 25.0
    d._open = False
    s.assert_done()


def test_scripted_silence_is_a_timeout_after_bounded_retries() -> None:
    seq = 0x15AA + 7
    s, d = scripted("silent", open_script() + [(req(seq + k, "?VR03E801"), None)
                                                for k in range(3)])
    d.open()
    t0 = d.clock.now()
    with pytest.raises(DriverTimeout, match="after 3 tries"):
        d.read_float(1000)
    assert d.clock.now() - t0 == pytest.approx(3 * 0.05)  # each try waited its timeout
    d._open = False
    s.assert_done()


def test_no_board_is_an_init_error() -> None:
    s, d = scripted("nobody", [(req(0x15AA + k, "?IF"), None) for k in range(3)])
    with pytest.raises(DriverInitError):
        d.open()
    s.assert_done()


def test_missing_port_and_unopenable_port() -> None:
    from tecctl.errors import DriverNotAvailable

    with pytest.raises(DriverNotAvailable):
        mecom.MeComDriver()
    with pytest.raises(DriverNotAvailable, match="cannot open"):
        mecom.MeComDriver(port="/dev/does-not-exist-tecctl").open()


# -- driver against the emulator, on an injected clock (no sockets, no sleeps) ----------------
def test_driver_against_emulator_positive_current_heats() -> None:
    clock = VirtualClock()
    board = PlantBoard(module="SN0001", clock=clock, noise=False)
    PEERS["emu"] = BoardLink(MeComBoard(board))
    d = mecom.MeComDriver(port="script://emu", clock=clock, limits=Limits(current_a=1.0))
    with d:
        assert board.limit_a == pytest.approx(1.0)
        assert not board.output_on
        d.enable_output()
        t0 = d.read().tc
        assert d.set_current(3.0) == 1.0  # clamped to the limit
        for _ in range(40):  # a host polling at 2 Hz keeps the board's watchdog fed
            clock.advance(0.5)
            s = d.read()
        assert s.current == pytest.approx(1.0)
        assert s.tc > t0 + 0.5
        assert board.output_on
    assert not board.output_on and board.command_a == 0.0


def test_link_lost_mid_run_is_an_operation_error_and_close_still_releases() -> None:
    clock = VirtualClock()
    emu = MeComBoard(PlantBoard(clock=clock), faults=FaultPlan.parse(["disconnect@9"]))
    PEERS["drop"] = BoardLink(emu)
    d = mecom.MeComDriver(port="script://drop", clock=clock)
    d.open()
    d.enable_output()  # request 8
    with pytest.raises(DriverOperationError, match="lost: socket disconnected"):
        d.read()  # request 9: the board drops the link instead of answering
    d.close()
    assert not d.is_open and emu.requests == 9  # close did not wait on the dead link


def test_delayed_reply_is_discarded_as_stale_and_the_retry_answers() -> None:
    """A reply later than the timeout arrives during the retry, is recognised by its sequence
    number and dropped; the retry's own reply (queued behind it on the wire) is taken."""
    clock = VirtualClock()
    emu = MeComBoard(PlantBoard(clock=clock, noise=False), faults=FaultPlan.parse(["delay@8"],
                     delay_s=0.08))
    PEERS["late"] = BoardLink(emu)
    d = mecom.MeComDriver(port="script://late", clock=clock, timeout=0.05)
    with d:
        t0 = clock.now()
        assert d.read_float(1010) == 25.0  # request 8 (late: open sends 7), then 9
        assert clock.now() - t0 == pytest.approx(0.08)
        assert (d.stats["retried"], d.stats["stale_replies"]) == (1, 1)


def test_non_finite_current_reading_trips_and_disables() -> None:
    """A NaN actual current is a reading the base class trips on (output off at once), not an
    operation error that leaves the stage on until the caller closes."""
    import math

    from tecctl.errors import LimitTrip

    clock = VirtualClock()
    emu = MeComBoard(PlantBoard(clock=clock))
    PEERS["nan-current"] = BoardLink(emu)
    d = mecom.MeComDriver(port="script://nan-current", clock=clock)
    with d:
        d.enable_output()
        d.set_current(0.5)
        emu.live[mecom.ACTUAL_CURRENT] = lambda: math.nan
        with pytest.raises(LimitTrip, match="non-numeric"):
            d.read()
        assert not emu.board.output_on and emu.board.command_a == 0.0


# -- fuzzing ----------------------------------------------------------------------------------
VALID = [GOLDEN_VALUE, GOLDEN_ACK, GOLDEN_ERROR, value(0x15AB, "TEC-1091 scripted   ")]


def _check(frame: bytes, expect: mecom.Expect) -> None:
    try:
        out = mecom.parse_reply(frame, 0, 0x15AB, 0x8F97, expect)
    except (mecom.FrameError, DeviceError):
        return
    text = frame.decode("ascii")
    if out == "":
        assert int(text[-5:-1], 16) == 0x8F97  # an ack carries our request's CRC
    else:
        assert xmodem(frame[:-5]) == int(text[-5:-1], 16)
    assert text[3:7] == "15AB"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=40), st.sampled_from(["value", "ack", "ident"]))
def test_fuzz_random_bytes(frame: bytes, expect: mecom.Expect) -> None:
    _check(frame, expect)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(VALID), st.lists(st.tuples(st.integers(0, 40), st.integers(0, 255)),
                                        min_size=1, max_size=3),
       st.sampled_from(["value", "ack", "ident"]))
def test_fuzz_mutated_frames_never_yield_unchecked_values(
        frame: bytes, edits: list[tuple[int, int]], expect: mecom.Expect) -> None:
    b = bytearray(frame)
    for pos, byte in edits:
        if pos < len(b):
            b[pos] = byte
        else:
            b.append(byte)
    _check(bytes(b), expect)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=60))
def test_fuzz_emulator_parser_never_crashes(data: bytes) -> None:
    MeComBoard(PlantBoard(clock=VirtualClock())).feed(data + b"\r")
