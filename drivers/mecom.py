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

**The board's own loop** (:class:`~tecctl.driver.OnBoardLoop`, ``tecctl deploy``): the driver
writes Target Object Temp (3000), Kp (3010, A/K), Ti (3011, s), Td (3012, s), the Current and
Voltage Limitation (2030, 2031), selects the temperature controller as the output's input
(2000 := 2) and enables the output; the board's setpoint ramp, Coarse Temp Ramp (3003, K/s),
where a deploy asks for one (a firmware without it answers error 5: :meth:`read_board_loop`
then reports no ramp); Save Data to Flash (108) only when asked, then it waits for
Flash Status (109) to read 0. The ids are the vendor's (pyMeCom ``mecom/commands.py``
TEC_PARAMETERS, commit 12aac00, 2025); the units of Kp on a given firmware are *unconfirmed*
(``mecom.md``): the deploy reads every value back and verifies the loop with a step before any
flash. A real board may also save parameters to flash by itself (some firmware treat 108 as an
auto-save switch, 0 = on): writing 0 is what saves under either reading.

pyserial is imported lazily, inside :meth:`MeComDriver._open_device`.
"""

from __future__ import annotations

import logging
import math
import random
import struct
from typing import Any, ClassVar, Literal

from tecctl.clock import Clock
from tecctl.driver import BoardLoopSettings, Driver, Limits, Sample
from tecctl.errors import (
    ConfigError,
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
# the board's own temperature controller and its flash (ids: pyMeCom mecom/commands.py,
# TEC_PARAMETERS at commit 12aac00)
SAVE_TO_FLASH = 108
FLASH_STATUS = 109
VOLTAGE_LIMITATION = 2031
TARGET_OBJECT_TEMP = 3000
BOARD_KP = 3010
BOARD_TI = 3011
BOARD_TD = 3012
#: the board's setpoint ramp (pyMeCom TEC_PARAMETERS at commit 12aac00 names them; units per
#: mecom.md: K/s and K); Proximity Width is read by nothing here, named for completeness
COARSE_TEMP_RAMP = 3003
PROXIMITY_WIDTH = 3002
#: "parameter not available": a firmware without the parameter
PARAM_NOT_AVAILABLE = 5
INPUT_LIVE = 1
INPUT_TEMPERATURE_CONTROLLER = 2
#: Flash Status polls after a save, and the wait between them (s, on the driver's clock)
FLASH_POLLS = 20
FLASH_POLL_S = 0.1

#: the board's stated response latency per transaction (s): what :meth:`MeComDriver.cycle_cost_s`
#: adds to the line time (the emulator's default, ``tecctl_drivers.emulators.serve``)
BOARD_LATENCY_S = 0.001
BITS_PER_BYTE = 10  # 8N1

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
    #: modules at their own addresses on one RS-485 line share the port (one driver each)
    share_port = True
    #: the board's own temperature loop runs (started here, not yet turned off)
    _board_loop_on: bool = False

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
        #: reads since the actual current was last read (the next read reads it when this
        #: reaches :attr:`current_readback_every`)
        self._reads_since_current = 0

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
                        payload_ok = parse_reply(reply, self.address, seq, req_crc, expect)
                        # a link faster than its baud (a pty, an instant test link): the board
                        # acted no later than its reply came
                        self.acted_at = min(self.acted_at, self.clock.now())
                        return payload_ok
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
        if not on:
            self._board_loop_on = False
        self._set(OUTPUT_ENABLE, encode_int32(1 if on else 0))

    def _set_current(self, amps: float) -> None:
        self._set(LIVE_SET_CURRENT, encode_float32(amps))

    def _apply_current_limit(self, amps: float) -> None:
        self._set(CURRENT_LIMITATION, encode_float32(amps))

    def _read(self) -> Sample:
        tc = self.read_float(OBJECT_TEMPERATURE)
        t = self.acted_at  # when the board took the reading, not when its reply arrived
        self._reads_since_current += 1
        if self._reads_since_current < self.current_readback_every:
            # one transaction saved: the base class reports the commanded current, marked
            return Sample(t=t, tc=tc, current=math.nan, current_measured=False)
        self._reads_since_current = 0
        # a non-finite reading is returned as it is: the base class trips on it (output off)
        return Sample(t=t, tc=tc, current=self.read_float(ACTUAL_CURRENT))

    def set_current_readback_every(self, every: int) -> None:
        super().set_current_readback_every(every)
        self._reads_since_current = every - 1  # the next read measures

    def _retried_requests(self) -> int:
        return self.stats["retried"]

    # -- the board's own loop (tecctl.driver.OnBoardLoop) ---------------------------------------
    def read_board_loop(self) -> BoardLoopSettings:
        self._require_open()
        return BoardLoopSettings(
            target_c=self.read_float(TARGET_OBJECT_TEMP), kp_a_per_k=self.read_float(BOARD_KP),
            ti_s=self.read_float(BOARD_TI), td_s=self.read_float(BOARD_TD),
            current_limit_a=self.read_float(CURRENT_LIMITATION),
            voltage_limit_v=self.read_float(VOLTAGE_LIMITATION), ramp_k_per_s=self._read_ramp())

    def _read_ramp(self) -> float | None:
        """Coarse Temp Ramp (K/s), or None where this firmware has no such parameter."""
        try:
            return self.read_float(COARSE_TEMP_RAMP)
        except DeviceError as exc:
            if exc.code == PARAM_NOT_AVAILABLE:
                return None
            raise

    def write_board_loop(self, settings: BoardLoopSettings) -> dict[str, float]:
        self._require_open()
        if not 0 < settings.current_limit_a <= self.limits.current_a:
            raise ConfigError(f"board current limit {settings.current_limit_a:g} A: must be in "
                              f"(0, {self.limits.current_a:g}] A, tecctl's --current-limit")
        self._check_target(settings.target_c)
        writes: dict[int, float] = {CURRENT_LIMITATION: settings.current_limit_a}
        if settings.voltage_limit_v is not None:
            writes[VOLTAGE_LIMITATION] = settings.voltage_limit_v
        writes.update({BOARD_KP: settings.kp_a_per_k, BOARD_TI: settings.ti_s,
                       BOARD_TD: settings.td_s})
        if settings.ramp_k_per_s is not None:  # before the target, so a new target ramps
            writes[COARSE_TEMP_RAMP] = settings.ramp_k_per_s
        writes[TARGET_OBJECT_TEMP] = settings.target_c
        for param, value in writes.items():
            self._set(param, encode_float32(value))
        # what the board was sent: FLOAT32, so rounded as the board stores it
        return {str(p): decode_float32(encode_float32(v)) for p, v in writes.items()}

    def set_board_target(self, target_c: float) -> None:
        self._require_open()
        self._check_target(target_c)
        self._set(TARGET_OBJECT_TEMP, encode_float32(target_c))

    def start_board_loop(self) -> None:
        self._require_open()
        if self.polarity == "reversed":
            # the host flips its own commands; the board's loop cannot be told to
            raise ConfigError("the board's own loop cannot run a module wired the wrong way "
                              "round (--polarity reversed): swap its leads first")
        self._set(INPUT_SELECTION, encode_int32(INPUT_TEMPERATURE_CONTROLLER))
        self._set(OUTPUT_ENABLE, encode_int32(1))
        self._board_loop_on = True

    def stop_board_loop(self) -> None:
        self._board_loop_on = False
        self._set(OUTPUT_ENABLE, encode_int32(0))

    def save_board_to_flash(self) -> None:
        self._require_open()
        self._set(SAVE_TO_FLASH, encode_int32(0))
        status = -1
        for _ in range(FLASH_POLLS):
            status = self.read_int(FLASH_STATUS)
            if status == 0:
                return
            self.clock.sleep_until(self.clock.now() + FLASH_POLL_S)
        raise DriverOperationError(f"MeCom board at address {self.address}: Flash Status (109) "
                                   f"still reads {status} after {FLASH_POLLS} polls; the "
                                   "configuration may not be saved")

    def release_running(self) -> None:
        if not (self._open and self._board_loop_on):
            raise DriverOperationError("release_running: the board's own loop is not running")
        self._open = False  # on purpose: close() would turn the output off
        self._close_device()

    def _check_target(self, target_c: float) -> None:
        lim = self.limits
        if not (math.isfinite(target_c) and lim.tc_min_c < target_c < lim.tc_max_c):
            raise ConfigError(f"board target {target_c:g} °C is outside the Tc safety window "
                              f"({lim.tc_min_c:g} .. {lim.tc_max_c:g} °C)")

    def transaction_cost_s(self, request: bytes, reply_len: int) -> float:
        """One request/reply exchange on the line: both frames at 10 bits a byte at
        :attr:`baud`, plus :data:`BOARD_LATENCY_S`. A ``socket://`` port is costed at the
        same baud: behind it is a serial line (a bridge, or the emulator's line model)."""
        return (len(request) + reply_len) * BITS_PER_BYTE / self.baud + BOARD_LATENCY_S

    def cycle_cost_s(self) -> float:
        """A cycle is three transactions, as MeCom has no request that reads several parameters
        (``?VR`` names one id and one instance; mecom.md): read 1000, read 1020, set 50001.
        ~24 ms at 57600 baud (122 bytes, 21.2 ms of line time, plus 3 x 1 ms latency); a cycle
        that skips the current readback (:meth:`current_readback_cost_s`) ~16 ms."""
        write = build_frame(self.address, 0, set_payload(LIVE_SET_CURRENT, encode_float32(0.0),
                                                         self.instance))
        return (2 * self.current_readback_cost_s()
                + self.transaction_cost_s(write, _ACK_LEN))

    def current_readback_cost_s(self) -> float:
        """One read transaction (1020 costs what 1000 does): ~8.1 ms at 57600 baud."""
        read = build_frame(self.address, 0, read_payload(ACTUAL_CURRENT, self.instance))
        return self.transaction_cost_s(read, _VALUE_LEN)

    def describe(self) -> dict[str, Any]:
        return {"driver": self.name, "port": self.port, "address": self.address,
                "baud": self.baud, "identification": self.identification,
                "timeout_s": self.timeout, "retries": self.retries, **self.stats}

