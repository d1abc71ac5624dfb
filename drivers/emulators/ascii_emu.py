"""An Arroyo-style TEC source (TECSource 5300-like) speaking its line protocol.

Independent of :mod:`tecctl_drivers.ascii` (it does not read the driver's table): commands are
matched case-insensitively with their SCPI short forms, one per line (``\\n``, a ``\\r`` before it
is ignored, several per line with ``;``). Set commands are silent; queries answer one line; an
error (unknown command, bad value) answers nothing and queues a code for ``ERR?``.

Faults count *queries* only (a silent set command has no reply to drop). An ``errorN`` fault
swallows that query's reply and queues code N, as the board does for a failed query.
"""

from __future__ import annotations

import math
import re
from collections import deque

from tecctl_drivers.emulators.board import FaultPlan, PlantBoard
from tecctl_drivers.emulators.mecom_emu import Out

SUPPORTED_FAULTS = frozenset({"drop", "garble", "delay", "error", "nan", "range", "frozen",
                              "disconnect"})
IDN = "Arroyo Instruments,5305 TECSource (tecctl emulator),EMU00001,1.0"
UNKNOWN, OUT_OF_RANGE, WRONG_MODE = 101, 102, 103
MAX_CURRENT = 5.0

_SET = re.compile(r"^(TEC:ITE|TEC:LIM:ITE|TEC:OUT)\s+(\S+)$")


class ArroyoBoard:
    """The protocol state machine; :meth:`feed` bytes in, :class:`Out` replies back."""

    def __init__(self, board: PlantBoard, faults: FaultPlan | None = None, idn: str = IDN) -> None:
        self.board = board
        self.faults = faults or FaultPlan(supported=SUPPORTED_FAULTS)
        self.idn = idn
        self.mode = "T"
        self.errors: deque[int] = deque(maxlen=16)
        self._buf = b""
        self.lines = 0

    def feed(self, data: bytes) -> list[Out]:
        self._buf += data
        outs: list[Out] = []
        while b"\n" in self._buf:
            raw, _, self._buf = self._buf.partition(b"\n")
            self.lines += 1
            try:
                line = raw.decode("ascii").strip()
            except UnicodeDecodeError:
                self.errors.append(UNKNOWN)
                continue
            for cmd in filter(None, (c.strip() for c in line.split(";"))):
                out = self.command(cmd)
                if out is not None:
                    outs.append(out)
        if len(self._buf) > 512:
            self._buf = b""
        return outs

    def tick(self) -> None:
        self.board.advance()
        self.board.check_watchdog()

    def command(self, cmd: str) -> Out | None:
        self.board.host_seen()
        up = cmd.upper()
        if not up.endswith("?"):
            self._set(up)
            return None
        fired = self.faults.on_request(self.board.clock.now())
        for f in fired:
            self.board.apply_fault(f)
        names = {f.name for f in fired}
        if "disconnect" in names:
            return Out(disconnect=True)
        err = next((f.code for f in fired if f.name == "error"), None)
        if err is not None:
            self.errors.append(err)
            return None
        reply = self._query(up)
        if reply is None or "drop" in names:
            return None
        data = (reply + "\r\n").encode("ascii")
        if "garble" in names:
            b = bytearray(data)
            b[len(b) // 2] = 0x23  # '#'
            b[0] = 0xFF
            data = bytes(b)
        return Out(data, delay=self.faults.delay_s if "delay" in names else 0.0)

    def _set(self, up: str) -> None:
        b = self.board
        if up == "*CLS":
            self.errors.clear()
            return
        if up.startswith("TEC:MODE:"):
            mode = up.split(":")[2]
            if mode not in ("ITE", "T", "R"):
                self.errors.append(UNKNOWN)
                return
            self.mode = mode
            self._apply()
            return
        m = _SET.match(up)
        if m is None:
            self.errors.append(UNKNOWN)
            return
        try:
            value = float(m[2])
        except ValueError:
            self.errors.append(OUT_OF_RANGE)
            return
        if not math.isfinite(value):
            self.errors.append(OUT_OF_RANGE)
            return
        if m[1] == "TEC:OUT":
            if value not in (0.0, 1.0):
                self.errors.append(OUT_OF_RANGE)
                return
            b.set_output(value == 1.0)
        elif m[1] == "TEC:LIM:ITE":
            if not 0.0 <= value <= MAX_CURRENT:
                self.errors.append(OUT_OF_RANGE)
                return
            b.set_limit(value)
        else:
            if abs(value) > MAX_CURRENT:
                self.errors.append(OUT_OF_RANGE)
                return
            if self.mode != "ITE":
                self.errors.append(WRONG_MODE)
                return
            b.set_command(value)

    def _apply(self) -> None:
        if self.mode != "ITE":
            self.board.set_command(0.0)

    def _query(self, up: str) -> str | None:
        b = self.board
        replies = {
            "*IDN?": lambda: self.idn,
            "TEC:T?": lambda: f"{b.cold_side():.4f}",
            "TEC:ITE?": lambda: f"{b.applied_current():.4f}",
            "TEC:V?": lambda: f"{b.voltage():.3f}",
            "TEC:OUT?": lambda: "1" if b.output_on else "0",
            "TEC:LIM:ITE?": lambda: f"{b.limit_a:.3f}",
            "TEC:MODE?": lambda: self.mode,
            "ERR?": lambda: str(self.errors.popleft() if self.errors else 0),
        }
        fn = replies.get(up)
        if fn is None:
            self.errors.append(UNKNOWN)
            return None
        return fn()
