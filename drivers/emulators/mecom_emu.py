"""A Meerstetter MeCom board (TEC-1091-like) around the simulated plant.

Written from ``mecom.md`` alone, independently of :mod:`tecctl_drivers.mecom` (its own CRC table,
regex parser and formatter), and to the character, so third-party clients (the vendor's pyMeCom
recognises replies by their length) work against it too:

- value reply ``!AASSSS`` + 8 hex + CRC; acknowledge ``!AASSSS`` + *the request's* CRC;
  identification: exactly 20 characters; error ``!AASSSS+EE`` + CRC;
- requests with a bad CRC, for another address, or unparsable are ignored (no reply), as a board
  on a shared RS-485 line must; address 255 is broadcast: executed, never answered.

The board's own temperature controller (input selection 2000 = 2) is emulated: a PID on the
object temperature at the board's own rate (:data:`BOARD_LOOP_PERIOD_S`, sampled between host
requests on the board's clock) toward Target Object Temp 3000, with Kp 3010 in A/K, Ti 3011 and
Td 3012 in s — the units of tecctl's gains (Ki = Kp/Ti, Kd = Kp·Td), see :class:`BoardPid` for
its law. The loop regulates on a *ramped* target, as a TEC-1091's does: Coarse Temp Ramp 3003
(K/s) moves it toward 3000, from the object temperature at the loop's first sample on (readable
as Target Object Temperature 1010 and Ramp Object Temperature 1011 while the loop runs). The ids
and names are pyMeCom's (``mecom/commands.py`` TEC_PARAMETERS, commit 12aac00, which gives no
units; K/s is ``mecom.md``'s). Proximity Width 3002 (K) is stored and read back but *not
modelled*: the vendor's use of it (a band around the target) is not specified in the sources at
hand, so it changes nothing here. ``ramp=False`` emulates a firmware without the ramp: 3002 and
3003 answer error 5 (parameter not available). Flash: Save Data to Flash (108) copies every
non-live parameter into a saved copy (Flash Status 109 reads 0, saved), and a reset (``RS``)
reloads the parameters from it (from the factory defaults where nothing was saved), as a reboot
does.

The emulator adds a host watchdog (a real board needs its own configured) for the host-driven
inputs (static and live current); the board's own loop needs no host and runs on without one.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass

from tecctl_drivers.emulators.board import Fault, FaultPlan, PlantBoard

SUPPORTED_FAULTS = frozenset({"drop", "badcrc", "garble", "delay", "error", "nan", "range",
                              "frozen", "disconnect"})
#: the setpoint ramp's parameters (pyMeCom TEC_PARAMETERS): a firmware without them answers 5
RAMP_PARAMS = (3002, 3003)
IDENT = "TEC-1091 tecctl-emu"
#: the board's own temperature loop runs every 10 ms (its own rate, not the host's)
BOARD_LOOP_PERIOD_S = 0.01
#: RAM-only parameters: never saved to flash, zero after a reset
LIVE_PARAMS = frozenset({50000, 50001, 50002})
#: writable FLOAT32 parameters' ranges (the emulator's own; a real board has its own limits)
FLOAT_RANGES: dict[int, tuple[float, float]] = {
    2030: (0.0, 10.0), 2031: (0.0, 10.0), 3000: (-40.0, 150.0),
    3010: (0.0, 1000.0), 3011: (0.0, 10000.0), 3012: (0.0, 1000.0),
    3002: (0.0, 200.0), 3003: (1e-3, 1000.0),  # a zero ramp would freeze the target
}  # padded to exactly 20 characters on the wire
BROADCAST = 0xFF


def _make_table() -> list[int]:
    table = []
    for n in range(256):
        c = n << 8
        for _ in range(8):
            c = (c << 1) ^ 0x1021 if c & 0x8000 else c << 1
        table.append(c & 0xFFFF)
    return table


_TABLE = _make_table()


def crc(data: bytes) -> int:
    """CRC-16/XMODEM, table-driven (the driver computes it bit by bit)."""
    c = 0
    for b in data:
        c = ((c << 8) & 0xFFFF) ^ _TABLE[(c >> 8) ^ b]
    return c


_REQUEST = re.compile(rb"#([0-9A-F]{2})([0-9A-F]{4})([ -~]*?)([0-9A-F]{4})")
_VR = re.compile(r"\?VR([0-9A-F]{4})([0-9A-F]{2})")
_VS = re.compile(r"VS([0-9A-F]{4})([0-9A-F]{2})([0-9A-F]{8})")


def f32_bits(x: float) -> int:
    return int(struct.unpack("<I", struct.pack("<f", x))[0])


def bits_f32(n: int) -> float:
    return float(struct.unpack("<f", struct.pack("<I", n))[0])


@dataclass
class Out:
    """What a transport does with one handled request: send ``data`` after ``delay`` seconds,
    and/or drop the link."""

    data: bytes = b""
    delay: float = 0.0
    disconnect: bool = False


class _Err(Exception):
    def __init__(self, code: int) -> None:
        self.code = code


class MeComBoard:
    """The board's protocol state machine. Feed it received bytes; it returns what to send.

    :param board: the plant and output stage.
    :param address: this board's MeCom address.
    :param faults: the fault plan (counts every request addressed to this board).
    :param ramp: whether the firmware has the setpoint ramp (3002, 3003; without: error 5 and
        the target steps).
    """

    def __init__(self, board: PlantBoard, address: int = 0, faults: FaultPlan | None = None,
                 ident: str = IDENT, ramp: bool = True) -> None:
        self.board = board
        self.address = address
        self.faults = faults or FaultPlan(supported=SUPPORTED_FAULTS)
        self.ident = ident[:20].ljust(20)
        self._buf = b""
        self.requests = 0
        self.ignored = 0
        # writable parameters and their values; every parameter's type ('f' FLOAT32, 'i' INT32)
        # factory values (the emulator's own choice): static current 0 A selected, so a board
        # out of the box drives nothing; the on-board PID's gains a soft PI; a 1 K/s ramp
        self.store: dict[int, float | int] = {
            2000: 0, 2010: 0, 2020: 0.0, 2021: 0.0, 2030: 2.0, 2031: 8.0, 3000: 25.0,
            3002: 1.0, 3003: 1.0, 3010: 1.0, 3011: 30.0, 3012: 0.0, 108: 0,
            50000: 0, 50001: 0.0, 50002: 0.0,
        }
        self.factory = dict(self.store)
        #: the saved copy (Save Data to Flash, 108); a reset reloads it over the factory values
        self.flash: dict[int, float | int] = {}
        self.flash_writes = 0
        self.types: dict[int, str] = {
            104: "i", 105: "i", 108: "i", 109: "i", 1000: "f", 1001: "f", 1010: "f", 1020: "f",
            1021: "f", 1200: "i", 2000: "i", 2010: "i", 2020: "f", 2021: "f", 2030: "f",
            2031: "f", 3000: "f", 3002: "f", 3003: "f", 3010: "f", 3011: "f", 3012: "f",
            1011: "f", 50000: "i", 50001: "f", 50002: "f",
        }
        if not ramp:
            for pid in RAMP_PARAMS:
                del self.store[pid], self.types[pid]
            self.factory = dict(self.store)
        self.loop = BoardPid(BOARD_LOOP_PERIOD_S)
        self._loop_next: float | None = None  # the board loop's next sampling instant
        self._ramped_c: float | None = None  # the ramped target the loop regulates on
        self.live: dict[int, Callable[[], float | int]] = {
            104: lambda: 2 if self.board.output_on else 1,
            105: lambda: 0,
            1000: self.board.cold_side,
            1001: self.board.sink,
            1010: self.ramped_target,
            1011: self.ramped_target,
            1020: self.board.applied_current,
            1021: self.board.voltage,
            1200: lambda: 0,
            109: lambda: 0,  # flash status: saved (the emulator saves at once)
        }
        self._apply()

    # -- bytes in, bytes out -------------------------------------------------------------------
    def feed(self, data: bytes) -> list[Out]:
        self._buf += data
        outs: list[Out] = []
        while b"\r" in self._buf:
            frame, _, self._buf = self._buf.partition(b"\r")
            start = frame.rfind(b"#")  # resynchronise on the last start character
            out = self.handle(frame[start:] if start >= 0 else frame)
            if out is not None:
                outs.append(out)
        if len(self._buf) > 256:  # line noise without CR
            self._buf = b""
        return outs

    def tick(self) -> None:
        """Advance the plant and run the watchdog (call often while serving)."""
        self._run_board_loop()
        self.board.advance()
        if self.store[2000] != 2 and self.board.check_watchdog():
            self.store[2010] = 0
            self.store[50001] = 0.0
            self._apply()

    def handle(self, frame: bytes) -> Out | None:
        """Handle one request frame (without its ``\\r``)."""
        m = _REQUEST.fullmatch(frame)
        if m is None or int(m[4], 16) != crc(frame[:-4]):
            self.ignored += 1
            return None
        addr = int(m[1], 16)
        if addr not in (self.address, BROADCAST):
            return None
        self._run_board_loop()  # the board's own loop ran up to this request
        self.board.host_seen()
        self.requests += 1
        seq, payload, req_crc = m[2].decode(), m[3].decode(), m[4].decode()
        fired = self.faults.on_request(self.board.clock.now())
        for f in fired:
            self.board.apply_fault(f)
        names = {f.name for f in fired}
        err = next((f for f in fired if f.name == "error"), None)
        if err is not None and err.code is not None:
            body: str | None = f"+{err.code:02X}"
        else:
            try:
                body = self._execute(payload)
            except _Err as e:
                body = f"+{e.code:02X}"
        if addr == BROADCAST:
            return None
        head = f"!{self.address:02X}{seq}"
        if body is None:  # acknowledge: carries the request's CRC
            text = head + req_crc
            crc_pos = len(head)
        else:
            text = head + body
            crc_pos = len(text)
            text += f"{crc(text.encode()):04X}"
        return self._faulty(text, crc_pos, names, fired)

    def _faulty(self, text: str, crc_pos: int, names: set[str], fired: list[Fault]) -> Out | None:
        if "disconnect" in names:
            return Out(disconnect=True)
        if "drop" in names:
            return None
        if "badcrc" in names:
            bad = (int(text[crc_pos:crc_pos + 4], 16) ^ 0x5A5A) & 0xFFFF
            text = text[:crc_pos] + f"{bad:04X}"
        data = (text + "\r").encode()
        if "garble" in names:
            data = _garble(data, self.requests)
        return Out(data, delay=self.faults.delay_s if "delay" in names else 0.0)

    # -- the parameter model -------------------------------------------------------------------
    def _execute(self, payload: str) -> str | None:
        """The reply body for a payload (None: acknowledge)."""
        if payload == "?IF":
            return self.ident
        if payload == "RS":  # a reboot: RAM from flash (factory values where nothing was saved)
            self.store = {**self.factory, **self.flash}
            self._loop_next = None
            self._apply()
            return None
        if payload.startswith("?VR"):
            m = _VR.fullmatch(payload)
            if m is None:
                raise _Err(4)
            pid = self._param(m[1], m[2])
            value = self.live[pid]() if pid in self.live else self.store[pid]
            return self._format(pid, value)
        if payload.startswith("VS"):
            m = _VS.fullmatch(payload)
            if m is None:
                raise _Err(4)
            pid = self._param(m[1], m[2])
            if pid not in self.store:
                raise _Err(6)
            self._write(pid, int(m[3], 16))
            return None
        raise _Err(1)

    def _param(self, pid_hex: str, inst_hex: str) -> int:
        pid = int(pid_hex, 16)
        if pid not in self.types:
            raise _Err(5)
        if int(inst_hex, 16) != 1:
            raise _Err(8)
        return pid

    def _format(self, pid: int, value: float | int) -> str:
        if self.types[pid] == "f":
            return f"{f32_bits(float(value)):08X}"
        return f"{int(value) & 0xFFFFFFFF:08X}"

    def _write(self, pid: int, raw: int) -> None:
        if self.types[pid] == "f":
            v: float | int = bits_f32(raw)
            if not math.isfinite(v):
                raise _Err(7)
            fv = float(v)
            lo, hi = FLOAT_RANGES.get(pid, (-10.0, 10.0))
            if not lo <= fv <= hi:
                raise _Err(7)
        else:
            v = raw - (1 << 32) if raw >= 1 << 31 else raw
            allowed = {2000: range(3), 2010: range(4), 50000: range(2), 108: range(2)}[pid]
            if v not in allowed:
                raise _Err(7)
        if pid == 108:  # Save Data to Flash: the configuration as it is now, live values aside
            self.flash = {k: val for k, val in self.store.items()
                          if k not in LIVE_PARAMS and k != 108}
            self.flash_writes += 1
            return
        self.store[pid] = v
        self._apply()

    def _apply(self) -> None:
        """Map the parameters onto the output stage."""
        s, b = self.store, self.board
        b.set_output(s[2010] == 1 or s[2010] == 3 or (s[2010] == 2 and s[50000] == 1))
        b.set_limit(float(s[2030]))
        if s[2000] == 0:
            b.set_command(float(s[2020]))
        elif s[2000] == 1 and s[50000] == 1:
            b.set_command(float(s[50001]))
        elif s[2000] == 2 and b.output_on:
            self._run_board_loop()  # the loop commands the output from its first sample on
            return
        else:
            b.set_command(0.0)
        self._loop_next = None

    def _run_board_loop(self) -> None:
        """Run the board's own temperature loop (input selection 2, output on) up to the clock's
        present, one :data:`BOARD_LOOP_PERIOD_S` sample at a time, each on the plant as it was
        at that instant; its first sample starts from the current the output drives then."""
        b, s = self.board, self.store
        if s[2000] != 2 or not b.output_on:
            self._loop_next = self._ramped_c = None
            return
        now = b.clock.now()
        if self._loop_next is None:
            self._loop_next = now
            self.loop.reset(b.applied_current())
            self._ramped_c = None
        while self._loop_next <= now:
            t = self._loop_next
            y = b.cold_side_at(t)
            if not math.isfinite(y):  # no reading to regulate on: the output goes off
                s[2010] = 0
                b.output_on = False
                b.command_a = 0.0
                self._loop_next = None
                self._ramped_c = None
                return
            r = self._ramp_step(y)
            b.command_a = self.loop.update(r, y, float(s[3010]), float(s[3011]),
                                           float(s[3012]), min(float(s[2030]), b.hw_limit_a))
            self._loop_next = t + self.loop.period_s

    def _ramp_step(self, y: float) -> float:
        """The ramped target one loop period on: from the object temperature ``y`` at the loop's
        first sample, toward 3000 by at most Coarse Temp Ramp (3003) · period (a firmware
        without the ramp: 3000 itself)."""
        target = float(self.store[3000])
        if 3003 not in self.store:
            self._ramped_c = target
            return target
        prev = y if self._ramped_c is None else self._ramped_c
        step = float(self.store[3003]) * self.loop.period_s
        self._ramped_c = prev + max(-step, min(step, target - prev))
        return self._ramped_c

    def ramped_target(self) -> float:
        """What the loop regulates on now (3000 while the loop does not run)."""
        self._run_board_loop()
        return float(self.store[3000]) if self._ramped_c is None else self._ramped_c


class BoardPid:
    """The board's own temperature controller: ISA-form PID on the object temperature,
    one call per period ``dt``::

        e = r - y
        u = Kp e + I + D,        clamped to ±limit (the Current Limitation 2030)
        D = a D - Kp Td (1 - a)(y - y_prev)/dt,   a = Tf/(Tf + dt), Tf = Td/10
        I += Kp e dt / Ti        (Ti = 0: no integral), unless the output is clamped and e
                                 would push it further (conditional integration); |I| <= limit

    Kp in A/K, Ti and Td in s: tecctl's Kp, Ki = Kp/Ti, Kd = Kp·Td. The derivative acts on the
    measurement (no kick on a new target), low-passed with Td/10, a common industrial choice; a
    real firmware's filter and anti-windup are its own (a deploy verifies the loop on the board).
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.reset(0.0)

    def reset(self, u0: float) -> None:
        self.integrator = u0
        self.derivative = 0.0
        self._y_prev: float | None = None

    def update(self, r: float, y: float, kp: float, ti: float, td: float, limit: float) -> float:
        dt = self.period_s
        e = r - y
        if self._y_prev is None:
            d = 0.0
        else:
            tf = td / 10.0
            a = tf / (tf + dt)
            d = a * self.derivative - kp * td * (1.0 - a) * (y - self._y_prev) / dt
        self.derivative, self._y_prev = d, y
        self.integrator = max(-limit, min(limit, self.integrator))
        v = kp * e + self.integrator + d
        u = max(-limit, min(limit, v))
        if ti > 0 and not (u != v and (e > 0) == (v > u)):
            self.integrator = max(-limit, min(limit, self.integrator + kp * e * dt / ti))
        return u


class MeComLine:
    """Several boards on one RS-485 line: every frame reaches every board (each parses it
    itself), the one whose address it names answers, a broadcast is executed by all and
    answered by none, and a frame for an address no board has gets no reply, as on a real
    line. Each board is its own module (its own plant, preset, serial, fault plan); the line's
    time (every transaction's bytes) is the transport's (:mod:`.serve` paces it).

    :param boards: the boards, with distinct addresses.
    """

    def __init__(self, boards: list[MeComBoard]) -> None:
        addresses = [b.address for b in boards]
        if not boards or len(set(addresses)) != len(addresses):
            raise ValueError(f"a line needs boards with distinct addresses, got {addresses}")
        if BROADCAST in addresses:
            raise ValueError("address 255 is the broadcast address, not a board's")
        self.boards = list(boards)

    def board(self, address: int) -> MeComBoard:
        return next(b for b in self.boards if b.address == address)

    def feed(self, data: bytes) -> list[Out]:
        outs: list[Out] = []
        for b in self.boards:
            outs += b.feed(data)
        return outs

    def tick(self) -> None:
        for b in self.boards:
            b.tick()


def _garble(data: bytes, salt: int) -> bytes:
    """Replace two characters inside the frame (never the CR) with junk."""
    b = bytearray(data)
    n = len(b) - 1
    for k in (1 + salt % max(1, n - 1), n // 2):
        if 0 <= k < n:
            b[k] = 0x3F if b[k] != 0x3F else 0xFF  # '?' or a non-ASCII byte
    return bytes(b)
