"""A TEC board speaking tecctl's CAN profile on a python-can bus.

The bit layout is written out here by hand from the profile (``tec_can.dbc``) — the emulator
does not use cantools — so a mistake in the DBC or in the driver's use of it shows up as a test
failure instead of cancelling out.

Faults count *status frames sent* since the host's first command (a board streams status
from power-on, so counting from the emulator's start would spend ``@N`` and ``@Ts`` before any
host is there): ``drop``/``badcrc`` (a CAN controller discards a bad-CRC
frame, so the host sees it as lost) skip one frame; ``garble`` sends one truncated frame;
``delay`` withholds status for ``delay_s``; ``errorN`` latches ErrorCode N (output off until
ClearFault); ``nan``/``range`` break the sensor; ``disconnect`` takes the node off the bus for
good; ``stuck`` repeats the last frame with a frozen counter.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

from tecctl_drivers.emulators.board import FaultPlan, PlantBoard

log = logging.getLogger(__name__)

SUPPORTED_FAULTS = frozenset({"drop", "badcrc", "garble", "delay", "error", "nan", "range",
                              "frozen", "disconnect", "stuck"})
COMMAND_BASE, STATUS_BASE = 0x200, 0x180
SNA_RAW = -(1 << 17)


def _signed(raw: int, bits: int) -> int:
    return raw - (1 << bits) if raw & (1 << (bits - 1)) else raw


def _field(value: float, scale: float, bits: int, lo: float, hi: float) -> int:
    """Scale, clamp to the documented range, and two's-complement into ``bits``."""
    v = min(hi, max(lo, value))
    return round(v / scale) & ((1 << bits) - 1)


def decode_command(data: bytes) -> dict[str, float]:
    w = int.from_bytes(data[:8].ljust(8, b"\0"), "little")
    return {
        "setpoint": _signed(w & 0xFFFF, 16) * 0.001,
        "limit": ((w >> 16) & 0xFFFF) * 0.001,
        "enable": float((w >> 32) & 1),
        "clear": float((w >> 33) & 1),
        "counter": float((w >> 60) & 0xF),
    }


def encode_status(tc: float, sink: float, current: float, voltage: float, output_on: bool,
                  watchdog: bool, sensor_fault: bool, over_temp: bool, error: int,
                  counter: int) -> bytes:
    t_raw = (SNA_RAW & 0x3FFFF) if math.isnan(tc) else _field(tc, 0.001, 18, -50.0, 130.0)
    w = t_raw
    w |= _field(sink, 0.1, 11, -40.0, 100.0) << 18
    w |= _field(current, 0.001, 13, -4.0, 4.0) << 29
    w |= _field(voltage, 0.02, 10, -10.0, 10.0) << 42
    w |= int(output_on) << 52 | int(watchdog) << 53 | int(sensor_fault) << 54
    w |= int(over_temp) << 55 | (error & 0xF) << 56 | (counter & 0xF) << 60
    return w.to_bytes(8, "little")


class CanBoard:
    """The board on ``bus`` (a python-can ``BusABC``) at ``node``.

    :param status_period: seconds between status frames (10 ms in the profile).
    Call :meth:`poll` repeatedly (tests, on an injected clock), or :meth:`start` a real-time
    thread.
    """

    def __init__(self, bus: Any, board: PlantBoard, node: int = 1,
                 faults: FaultPlan | None = None, status_period: float = 0.01) -> None:
        self.bus = bus
        self.board = board
        self.node = node
        self.faults = faults or FaultPlan(supported=SUPPORTED_FAULTS)
        self.status_period = status_period
        self.counter = 0
        self.error = 0
        self.watchdog_latched = False
        self.enable_cmd = False
        self.silent = False
        self.stuck: bytes | None = None
        self.hold_until = -math.inf
        self._last_cmd_counter: int | None = None
        self._next_status = board.clock.now()
        self.frames_sent = 0
        self.commands = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def next_status_due(self) -> float:
        """When (on the board's clock) the next status frame goes out."""
        return self._next_status

    # -- one step ----------------------------------------------------------------------------
    def poll(self, wait: float = 0.0) -> None:
        """Handle received commands (waiting up to ``wait`` s for the first), run the watchdog,
        and send a status frame when one is due."""
        msg = self.bus.recv(timeout=wait) if wait > 0 else self.bus.recv(timeout=0.0)
        while msg is not None:
            self._on_frame(msg)
            msg = self.bus.recv(timeout=0.0)
        self.board.advance()
        if self.board.check_watchdog():
            self.watchdog_latched = True
        now = self.board.clock.now()
        if now >= self._next_status:
            self._next_status = max(self._next_status + self.status_period, now)
            self._send_status(now)

    def _on_frame(self, msg: Any) -> None:
        if self.silent or msg.arbitration_id != COMMAND_BASE + self.node or msg.is_extended_id:
            return
        if len(msg.data) != 8:
            return
        c = decode_command(bytes(msg.data))
        counter = int(c["counter"])
        if counter == self._last_cmd_counter:
            return  # a repeated frame: a stuck host does not feed the watchdog
        self._last_cmd_counter = counter
        self.commands += 1
        b = self.board
        b.host_seen()
        if c["clear"]:
            self.error = 0
        enable = bool(c["enable"])
        if not enable:
            self.watchdog_latched = False
        b.set_limit(c["limit"])
        b.set_command(c["setpoint"])
        b.set_output(enable and not self.watchdog_latched and self.error == 0)
        self.enable_cmd = enable

    def _send_status(self, now: float) -> None:
        import can

        if self.silent:
            return
        fired = self.faults.on_request(now) if self.commands else []
        names = {f.name for f in fired}
        for f in fired:
            self.board.apply_fault(f)
            if f.name == "error" and f.code:
                self.error = f.code & 0xF
                self.board.set_output(False)
        if "disconnect" in names:
            self.silent = True
            log.warning("fault: node %d leaves the bus", self.node)
            return
        if "delay" in names:
            self.hold_until = now + self.faults.delay_s
        if now < self.hold_until or names & {"drop", "badcrc"}:
            return
        if "stuck" in names and self.stuck is None:
            self.stuck = self._status_bytes()
        if self.stuck is not None:
            data = self.stuck
        else:
            self.counter = (self.counter + 1) & 0xF
            data = self._status_bytes()
        if "garble" in names:
            data = data[:5]
        # stamped on the board's clock: a bus that preserves timestamps (the tests' virtual-time
        # link) delivers when the frame left; a real bus stamps its own reception time over it
        msg = can.Message(arbitration_id=STATUS_BASE + self.node, data=data, is_extended_id=False,
                          timestamp=now)
        try:
            self.bus.send(msg)
            self.frames_sent += 1
        except can.CanError as exc:
            log.warning("status send failed: %s", exc)

    def _status_bytes(self) -> bytes:
        b = self.board
        tc = b.cold_side()
        return encode_status(tc, b.sink(), b.applied_current(), b.voltage(), b.output_on,
                             self.watchdog_latched, b.sensor_fault == "nan", tc > 100.0,
                             self.error, self.counter)

    # -- real time ---------------------------------------------------------------------------
    def run(self) -> None:
        while not self._stop.is_set():
            wait = max(0.0, self._next_status - self.board.clock.now())
            self.poll(wait=min(wait, self.status_period))

    def start(self) -> CanBoard:
        self._thread = threading.Thread(target=self.run, name="CanBoard", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> CanBoard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
