"""Meerstetter MeCom driver (TEC-1089/1090/1091/1092/1122/1123) over a serial port or any pyserial URL.

The protocol facts are those of ``mecom.md`` (the vendor's document 5117): ASCII frames
``#``/``!`` + address (2 hex) + sequence (4 hex) + payload + CRC-16/XMODEM (4 hex) + ``\\r``.

The host drives the current itself (a host-side controller): at open the driver selects the live
current input (2000 := 1), enables live values (50000 := 1), zeroes the live current and writes
tecctl's current limit into the board's Current Limitation (2030); every cycle it writes Live Set
Current (50001, RAM only: it does not wear flash) and reads Object Temperature (1000) and Actual
Output Current (1020). Output Stage Enable (2010) is 1 while a run is on and 0 on every way out.

Reply timeouts run on the driver's clock: the monotonic clock unless one is injected (a virtual
clock needs a link that advances it while the driver waits, as the tests' ``script://`` port does).

Every reply is checked: the start character, the address, the sequence number (a stale reply to an
earlier try is discarded), the CRC (for an acknowledge: the CRC of *our* request). A lost or
corrupt reply is retried with a fresh sequence number, at most ``retries`` times, then
:class:`~tecctl.errors.DriverTimeout`. An error reply raises
:class:`~tecctl.errors.DeviceError` with the board's code and meaning (codes 2 "device busy" and
3 "general communication error" are transient and retried first).

**Watchdog**: a real MeCom board keeps driving the last live current if the host dies. Configure
the board's own communication watchdog / fallback behaviour (vendor service software) before
running unattended; tecctl cannot do it for you. The emulator (``tecctl emulate mecom``) has one.

pyserial is imported lazily, inside :meth:`MeComDriver._open_device`.
"""

from __future__ import annotations

import logging
import random
import struct
from typing import Any, ClassVar, Literal

from tecctl.clock import Clock
from tecctl.driver import Driver, Limits, Sample
from tecctl.errors import (
    DeviceError,
    DriverInitError,
    DriverNotAvailable,
    DriverOperationError,
    DriverTimeout,
)
from tecctl_drivers.serial_link import SerialLink

log = logging.getLogger(__name__)

ERROR_MEANINGS: dict[int, str] = {
    1: "command not available",
    2: "device busy",
    3: "general communication error",
    4: "format error",
    5: "parameter not available",
    6: "parameter read-only",
    7: "value out of range",
    8: "instance not available",
    9: "parameter general failure",
}
#: device errors that a retry may clear
TRANSIENT_CODES = frozenset({2, 3})

# parameter ids (mecom.md)
DEVICE_STATUS = 104
ERROR_NUMBER = 105
OBJECT_TEMPERATURE = 1000
SINK_TEMPERATURE = 1001
ACTUAL_CURRENT = 1020
ACTUAL_VOLTAGE = 1021
INPUT_SELECTION = 2000
OUTPUT_ENABLE = 2010
CURRENT_LIMITATION = 2030
LIVE_ENABLE = 50000
LIVE_SET_CURRENT = 50001

IDENT_LENGTH = 20
# reply lengths including '!' and '\r': ack, error, value, identification
_ACK_LEN, _ERR_LEN, _VALUE_LEN, _IDENT_LEN = 12, 15, 20, 12 + IDENT_LENGTH
_FRAME_LENGTHS = (_ACK_LEN, _ERR_LEN, _VALUE_LEN, _IDENT_LEN)
_HEX = frozenset("0123456789ABCDEF")

Expect = Literal["value", "ack", "ident"]


class FrameError(DriverOperationError):
    """A reply that is not a valid MeCom frame for the request (bad CRC, length, address, ...)."""


# -- pure protocol functions ------------------------------------------------------------------
def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM: polynomial 0x1021, init 0, no reflection, no final XOR."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def build_frame(address: int, sequence: int, payload: str, start: str = "#") -> bytes:
    """One complete frame (with CRC and ``\\r``)."""
    if not 0 <= address <= 0xFF:
        raise ValueError(f"MeCom address must be 0-255, got {address}")
    body = f"{start}{address:02X}{sequence & 0xFFFF:04X}{payload}".encode("ascii")
    return body + f"{crc16_xmodem(body):04X}\r".encode("ascii")


def encode_float32(value: float) -> str:
    return f"{int.from_bytes(struct.pack('>f', value), 'big'):08X}"


def decode_float32(text: str) -> float:
    return float(struct.unpack(">f", _hex32(text).to_bytes(4, "big"))[0])


def encode_int32(value: int) -> str:
    if not -(2**31) <= value < 2**32:
        raise ValueError(f"INT32 out of range: {value}")
    return f"{value & 0xFFFFFFFF:08X}"


def decode_int32(text: str) -> int:
    v = _hex32(text)
    return v - (1 << 32) if v & 0x80000000 else v


def _hex32(text: str) -> int:
    if len(text) != 8 or not set(text) <= _HEX:
        raise FrameError(f"not an 8-hex-digit value: {text!r}")
    return int(text, 16)


def read_payload(param: int, instance: int = 1) -> str:
    return f"?VR{param:04X}{instance:02X}"


def set_payload(param: int, value: str, instance: int = 1) -> str:
    return f"VS{param:04X}{instance:02X}{value}"


def parse_reply(frame: bytes, address: int, sequence: int, request_crc: int, expect: Expect) -> str:
    """Check one reply frame against the request it answers; return its payload.

    :returns: the 8 hex digits of a value, ``""`` for an acknowledge, the 20 characters of an
        identification.
    :raises FrameError: anything malformed, a wrong address or sequence, a CRC that does not check.
    :raises DeviceError: a valid error reply.
    """
    try:
        text = frame.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError(f"non-ASCII bytes in reply {frame!r}") from None
    if not text.endswith("\r"):
        raise FrameError(f"reply not terminated by CR: {text!r}")
    text = text[:-1]
    if len(text) < _ACK_LEN - 1 or text[0] != "!":
        raise FrameError(f"not a MeCom reply: {text!r}")
    head, payload, crc_text = text[1:7], text[7:-4], text[-4:]
    if not (set(head) <= _HEX and set(crc_text) <= _HEX):
        raise FrameError(f"malformed header or CRC in {text!r}")
    crc = int(crc_text, 16)
    seq_ok = int(head[2:], 16) == sequence & 0xFFFF
    if payload == "":
        # an acknowledge carries the CRC of the request it answers, so one for an earlier try
        # cannot be checked here: it is stale whatever its CRC
        if not seq_ok:
            raise StaleReply(f"acknowledge for sequence {head[2:]}, expected {sequence:04X}")
        if crc != request_crc:
            raise FrameError(f"acknowledge carries CRC {crc:04X}, request had {request_crc:04X}")
    elif crc != crc16_xmodem(text[:-4].encode("ascii")):
        raise FrameError(f"CRC mismatch in {text!r}")
    if int(head[:2], 16) != address:
        raise FrameError(f"reply from address {int(head[:2], 16)}, expected {address}")
    if not seq_ok:
        raise StaleReply(f"reply sequence {head[2:]}, expected {sequence & 0xFFFF:04X}")
    if len(payload) == 3 and payload[0] == "+" and set(payload[1:]) <= _HEX:
        code = int(payload[1:], 16)
        raise DeviceError(code, ERROR_MEANINGS.get(code, "unknown error"))
    want = {"value": 8, "ack": 0, "ident": IDENT_LENGTH}[expect]
    if len(payload) != want:
        raise FrameError(f"expected a {expect} reply, got payload {payload!r}")
    if expect == "value":
        _hex32(payload)
    return payload


class StaleReply(FrameError):
    """A valid-looking reply with another sequence number (a late answer to an earlier try)."""


# -- the driver -------------------------------------------------------------------------------
class MeComDriver(SerialLink, Driver):
    """A Meerstetter TEC controller driven in live-current mode.

    :param port: serial device (``/dev/ttyUSB0``) or any pyserial URL (``socket://host:50000``,
        ``loop://``, ``rfc2217://…``). Required.
    :param address: the board's MeCom address (0 is the factory default; 255 broadcasts and gets
        no reply, so it is refused).
    :param baud: serial speed; MeCom boards default to 57600 (ignored by socket URLs).
    :param timeout: seconds to wait for each reply before retrying.
    :param retries: extra tries after a lost or corrupt reply before :class:`DriverTimeout`;
        bounded so a dead link ends a run within ``(retries + 1) * timeout`` per request.
    :param channel: the MeCom instance (output channel) of a multi-channel board.
    :param sequence_start: first sequence number (random if None; fixed in scripted tests).
    """

    name: ClassVar[str] = "mecom"
    description: ClassVar[str] = "Meerstetter TEC boards over MeCom serial/TCP"
    link_name = "MeCom board"

    def __init__(self, *, port: str | None = None, address: int = 0, baud: int = 57600,
                 timeout: float = 0.25, retries: int = 2, instance: int = 1,
                 sequence_start: int | None = None, limits: Limits | None = None,
                 clock: Clock | None = None, polarity: str = "normal") -> None:
        super().__init__(limits=limits, timeout=timeout, clock=clock, polarity=polarity)
        if not port:
            raise DriverNotAvailable("the mecom driver needs --port (a device or a pyserial URL)")
        if not 0 <= address <= 254:
            raise ValueError(f"MeCom address must be 0-254 (255 is broadcast), got {address}")
        if retries < 0:
            raise ValueError("retries must be >= 0")
        self.port = port
        self.address = address
        self.baud = baud
        self.retries = retries
        self.instance = instance
        self._seq = random.randrange(0x10000) if sequence_start is None else sequence_start
        self._ser: Any = None
        self._rx = bytearray()
        self._link_lost: str | None = None
        self.identification = ""
        #: counters for the log: retried requests, discarded stale replies
        self.stats = {"requests": 0, "retried": 0, "stale_replies": 0}

    # -- transport ---------------------------------------------------------------------------
    def _open_device(self) -> None:
        self._open_link(self.baud, self.timeout, "MeCom port")
        try:
            self.identification = self._request("?IF", "ident").rstrip()
            status = decode_int32(self._request(read_payload(DEVICE_STATUS, self.instance),
                                                "value"))
            if status == 3:
                err = decode_int32(self._request(read_payload(ERROR_NUMBER, self.instance),
                                                 "value"))
                raise DriverInitError(f"MeCom board at address {self.address} is in error state "
                                      f"(error number {err}); clear it on the board first")
            self._set(OUTPUT_ENABLE, encode_int32(0))
            self._set(INPUT_SELECTION, encode_int32(1))
            self._set(LIVE_ENABLE, encode_int32(1))
            self._set(LIVE_SET_CURRENT, encode_float32(0.0))
        except DriverTimeout as exc:
            self._release()
            raise DriverInitError(f"no MeCom board answers at address {self.address} on "
                                  f"{self.port}: {exc}") from None
        except BaseException:
            self._release()
            raise


    def _read_frame(self, deadline: float) -> bytes | None:
        """The next ``\\r``-terminated frame, or None at the deadline. Reads in chunks sized to
        the next possible reply length, so a whole reply usually comes in one call."""
        while True:
            end = self._rx.find(b"\r")
            if end >= 0:
                frame = bytes(self._rx[:end + 1])
                del self._rx[:end + 1]
                return frame
            if len(self._rx) >= _IDENT_LEN:
                self._rx.clear()
                raise FrameError("over-long reply without CR")
            if self.clock.now() >= deadline:
                return None
            want = next(n for n in _FRAME_LENGTHS if n > len(self._rx)) - len(self._rx)
            self._read_chunk(want)

    # -- requests ----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFFFF
        return seq

    def _request(self, payload: str, expect: Expect) -> str:
        """Send one request and return the checked reply payload (retrying bounded)."""
        last = "no reply"
        self.stats["requests"] += 1
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retried"] += 1
                self._rx.clear()
                try:
                    self._ser.reset_input_buffer()
                except Exception as exc:
                    raise self._lost(exc) from None
            seq = self._next_seq()
            frame = build_frame(self.address, seq, payload)
            req_crc = int(frame[-5:-1], 16)
            self._write_bytes(frame)
            deadline = self.clock.now() + self.timeout
            try:
                while True:
                    reply = self._read_frame(deadline)
                    if reply is None:
                        last = f"no reply within {self.timeout:g} s"
                        break
                    try:
                        return parse_reply(reply, self.address, seq, req_crc, expect)
                    except StaleReply:
                        self.stats["stale_replies"] += 1
                        continue
            except DeviceError as exc:
                if exc.code in TRANSIENT_CODES and attempt < self.retries:
                    last = str(exc)
                    continue
                raise
            except FrameError as exc:
                last = str(exc)
                log.debug("MeCom %s: %s (try %d)", payload, exc, attempt + 1)
        raise DriverTimeout(f"MeCom {payload}: no valid reply after {self.retries + 1} tries "
                            f"({last})")

    def _set(self, param: int, value: str) -> None:
        self._request(set_payload(param, value, self.instance), "ack")

    def read_float(self, param: int) -> float:
        return decode_float32(self._request(read_payload(param, self.instance), "value"))

    def read_int(self, param: int) -> int:
        return decode_int32(self._request(read_payload(param, self.instance), "value"))

    # -- the Driver hooks --------------------------------------------------------------------
    def _set_output(self, on: bool) -> None:
        self._set(OUTPUT_ENABLE, encode_int32(1 if on else 0))

    def _set_current(self, amps: float) -> None:
        self._set(LIVE_SET_CURRENT, encode_float32(amps))

    def _apply_current_limit(self, amps: float) -> None:
        self._set(CURRENT_LIMITATION, encode_float32(amps))

    def _read(self) -> Sample:
        tc = self.read_float(OBJECT_TEMPERATURE)
        t = self.clock.now()
        # a non-finite reading is returned as it is: the base class trips on it (output off)
        return Sample(t=t, tc=tc, current=self.read_float(ACTUAL_CURRENT))

    def describe(self) -> dict[str, Any]:
        return {"driver": self.name, "port": self.port, "address": self.address,
                "baud": self.baud, "identification": self.identification,
                "timeout_s": self.timeout, "retries": self.retries, **self.stats}

