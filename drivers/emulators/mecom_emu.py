"""A Meerstetter MeCom board (TEC-1091-like) around the simulated plant.

Written from ``mecom.md`` alone, independently of :mod:`tecctl_drivers.mecom` (its own CRC table,
regex parser and formatter), and to the character, so third-party clients (the vendor's pyMeCom
recognises replies by their length) work against it too:

- value reply ``!AASSSS`` + 8 hex + CRC; acknowledge ``!AASSSS`` + *the request's* CRC;
  identification: exactly 20 characters; error ``!AASSSS+EE`` + CRC;
- requests with a bad CRC, for another address, or unparsable are ignored (no reply), as a board
  on a shared RS-485 line must; address 255 is broadcast: executed, never answered.

Not emulated: the on-board temperature controller (input selection 2 drives zero current) and
flash storage. The emulator adds a host watchdog (a real board needs its own configured).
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
IDENT = "TEC-1091 tecctl-emu"  # padded to exactly 20 characters on the wire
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
    """

    def __init__(self, board: PlantBoard, address: int = 0, faults: FaultPlan | None = None,
                 ident: str = IDENT) -> None:
        self.board = board
        self.address = address
        self.faults = faults or FaultPlan(supported=SUPPORTED_FAULTS)
        self.ident = ident[:20].ljust(20)
        self._buf = b""
        self.requests = 0
        self.ignored = 0
        # writable parameters and their values; every parameter's type ('f' FLOAT32, 'i' INT32)
        self.store: dict[int, float | int] = {
            2000: 2, 2010: 0, 2020: 0.0, 2021: 0.0, 2030: 2.0, 2031: 8.0, 3000: 25.0,
            50000: 0, 50001: 0.0, 50002: 0.0,
        }
        self.types: dict[int, str] = {
            104: "i", 105: "i", 1000: "f", 1001: "f", 1010: "f", 1020: "f", 1021: "f", 1200: "i",
            2000: "i", 2010: "i", 2020: "f", 2021: "f", 2030: "f", 2031: "f", 3000: "f",
            50000: "i", 50001: "f", 50002: "f",
        }
        self.live: dict[int, Callable[[], float | int]] = {
            104: lambda: 2 if self.board.output_on else 1,
            105: lambda: 0,
            1000: self.board.cold_side,
            1001: self.board.sink,
            1010: lambda: self.store[3000],
            1020: self.board.applied_current,
            1021: self.board.voltage,
            1200: lambda: 0,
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
        self.board.advance()
        if self.board.check_watchdog():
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
        if payload == "RS":
            self.store.update({2010: 0, 50000: 0, 50001: 0.0})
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
            if (pid in (2030, 2031) and not 0.0 <= fv <= 10.0) or abs(fv) > 10.0:
                raise _Err(7)
        else:
            v = raw - (1 << 32) if raw >= 1 << 31 else raw
            allowed = {2000: range(3), 2010: range(4), 50000: range(2)}[pid]
            if v not in allowed:
                raise _Err(7)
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
        else:
            b.set_command(0.0)


def _garble(data: bytes, salt: int) -> bytes:
    """Replace two characters inside the frame (never the CR) with junk."""
    b = bytearray(data)
    n = len(b) - 1
    for k in (1 + salt % max(1, n - 1), n // 2):
        if 0 <= k < n:
            b[k] = 0x3F if b[k] != 0x3F else 0xFF  # '?' or a non-ASCII byte
    return bytes(b)
