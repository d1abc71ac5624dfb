"""tecctl's CAN TEC profile over python-can (socketcan, PCAN, Kvaser, virtual, …).

No public TEC CAN protocol exists, so tecctl defines one: :file:`tec_can.dbc` (shipped in this
package, decoded with cantools) is the specification — frame ids, signal layout, resolutions,
ranges and the board's watchdog are stated there. In short: the host sends ``TEC_Command`` at
0x200 + node (current setpoint, current limit, output enable, rolling counter) on every change
and at least every 100 ms; the board sends ``TEC_Status`` at 0x180 + node every 10 ms (cold-side
and sink temperature, actual current and voltage, status bits, error code, rolling counter) and
turns its output off when commands stop for 500 ms.

:meth:`read` returns the newest status frame; one older than ``timeout`` is stale (so is a frame
whose counter does not advance — a frozen board — which is ignored), and when no fresh frame comes
within ``timeout`` more, :meth:`read` raises :class:`~tecctl.errors.DriverTimeout`. A latched ``ErrorCode``
raises :class:`~tecctl.errors.DeviceError` with the meaning from the DBC; a failed sensor reads
as NaN, which the base driver turns into a limit trip.

Every age and timeout is measured on the driver's clock: the monotonic clock unless one is injected
(a virtual clock needs a bus that advances it while the driver waits, as the tests' bus does). A
status is dated when it reached the host, by the interface's reception timestamp (python-can's
``Message.timestamp``, on the wall clock — or on the clock a bus names as ``timestamp_clock``), not
when the driver happened to drain it: a 10 Hz sweep reading a 100 Hz stream would otherwise date a
reading up to a read period late, and a board that stopped sending later still. A timestamp the
driver cannot relate to its clock (none, or more than :data:`MAX_FRAME_AGE_S` off) dates the frame
when it was drained.

python-can and cantools are imported lazily, inside :meth:`CanDriver._open_device`.
"""

from __future__ import annotations

import logging
import math
import time
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from tecctl.clock import Clock
from tecctl.driver import Driver, Limits, Sample
from tecctl.errors import (
    DeviceError,
    DriverInitError,
    DriverNotAvailable,
    DriverOperationError,
    DriverTimeout,
)

log = logging.getLogger(__name__)

COMMAND_BASE = 0x200
STATUS_BASE = 0x180
KEEPALIVE_S = 0.1
#: a reception timestamp further than this from the bus's clock is on a clock the driver cannot
#: relate to its own (an adapter's free-running hardware clock)
MAX_FRAME_AGE_S = 1.0
#: frames one drain takes at most (a flooded bus cannot hold a read forever; 1 s of a full
#: 1 Mbit/s bus is ~8,000 frames)
MAX_DRAIN_FRAMES = 10_000
SNA_BELOW_C = -131.0  # ColdSideTemp raw -131072 (-131.072 degC) is "signal not available"


def dbc_path() -> Path:
    return Path(str(resources.files("tecctl_drivers").joinpath("tec_can.dbc")))


def load_database(path: str | Path | None = None) -> Any:
    import cantools

    return cantools.database.load_file(str(path or dbc_path()))


class CanDriver(Driver):
    """A TEC board speaking tecctl's CAN profile.

    :param interface: python-can interface name (``socketcan``, ``pcan``, ``kvaser``,
        ``virtual``, …); None uses python-can's own configuration (``~/.canrc``, env).
    :param channel: python-can channel (``can0``, ``PCAN_USBBUS1``, a virtual bus name).
    :param address: the board's node id (1-127, CANopen style).
    :param timeout: the oldest status frame (s) a read accepts; also how long :meth:`open`
        waits for the board's first status.
    :param bitrate: passed to python-can where the interface takes one.
    :param dbc: another DBC with the same message and signal names (a board variant).
    """

    name: ClassVar[str] = "can"
    description: ClassVar[str] = "tecctl CAN TEC profile over python-can"

    def __init__(self, *, interface: str | None = None, channel: str | None = None,
                 address: int = 1, timeout: float = 0.2, bitrate: int | None = None,
                 dbc: str | Path | None = None, limits: Limits | None = None,
                 clock: Clock | None = None, polarity: str = "normal") -> None:
        super().__init__(limits=limits, timeout=timeout, clock=clock, polarity=polarity)
        if not 1 <= address <= 127:
            raise ValueError(f"CAN node id must be 1-127, got {address}")
        self.interface = interface
        self.channel = channel
        self.node = address
        self.bitrate = bitrate
        self.dbc = dbc
        self.command_id = COMMAND_BASE + address
        self.status_id = STATUS_BASE + address
        self._bus: Any = None
        self._db: Any = None
        self._cmd_msg: Any = None
        self._status_msg: Any = None
        self._counter = 0
        self._command = {"CurrentSetpoint": 0.0, "CurrentLimit": 0.0, "OutputEnable": 0,
                         "ClearFault": 0}
        self._last_sent = -math.inf
        self._latest: dict[str, Any] | None = None
        self._latest_rx = -math.inf
        self._latest_fresh = False
        self._last_counter: int | None = None
        self._enabled_at = math.inf
        self.stats = {"status_frames": 0, "lost_status_frames": 0, "repeated_status": 0,
                      "bad_frames": 0, "command_frames": 0}

    # -- bus ---------------------------------------------------------------------------------
    def _open_device(self) -> None:
        try:
            import can
        except ImportError as exc:  # pragma: no cover - python-can is a dependency
            raise DriverNotAvailable(f"python-can is not installed: {exc}") from exc
        self._db = load_database(self.dbc)
        self._cmd_msg = self._db.get_message_by_name("TEC_Command")
        self._status_msg = self._db.get_message_by_name("TEC_Status")
        # no can_filters: python-can's recv(timeout=0) returns None at the first frame its own
        # (software) filter drops, so a drain stopped at every other node's frame - or, on
        # udp_multicast, at the echo of our own command - and left the newest status queued: the
        # driver read a status one read period old. _take keeps only the status frames.
        kwargs: dict[str, Any] = {}
        if self.interface is not None:
            kwargs["interface"] = self.interface
        if self.channel is not None:
            kwargs["channel"] = self.channel
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriverNotAvailable(f"cannot open CAN interface {self.interface!r} channel "
                                     f"{self.channel!r}: {exc}") from None
        try:
            self._command.update(CurrentSetpoint=0.0, OutputEnable=0, ClearFault=0)
            self._send_command()
            self._wait_status(self.clock.now() + max(self.timeout, 0.05))
            if self._latest is None:
                raise DriverInitError(f"no status frame (0x{self.status_id:03X}) from CAN node "
                                      f"{self.node} within {self.timeout:g} s")
        except BaseException:
            self._release()
            raise

    def _close_device(self) -> None:
        self._release()

    def _release(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception as exc:
                log.debug("CAN shutdown: %s", exc)
            self._bus = None

    def _send_command(self) -> None:
        import can

        if self._bus is None:
            raise DriverOperationError("CAN bus is not open")
        self._counter = (self._counter + 1) & 0xF
        sig = dict(self._command, Counter=self._counter)
        data = self._cmd_msg.encode(sig, scaling=True, strict=True)
        msg = can.Message(arbitration_id=self.command_id, data=data, is_extended_id=False)
        try:
            self._bus.send(msg, timeout=self.timeout)
        except (can.CanError, OSError) as exc:
            raise DriverOperationError(f"CAN send to node {self.node} failed: {exc}") from None
        self._last_sent = self.clock.now()
        self.stats["command_frames"] += 1

    def _take(self, msg: Any) -> None:
        """Decode one received frame into the latest status, if it is a valid, new one."""
        if msg.arbitration_id != self.status_id or msg.is_extended_id or msg.is_remote_frame:
            return
        if msg.is_error_frame or len(msg.data) != self._status_msg.length:
            self.stats["bad_frames"] += 1
            return
        try:
            sig = self._status_msg.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception:  # cantools raises several types for undecodable data
            self.stats["bad_frames"] += 1
            return
        counter = int(sig["Counter"])
        if self._last_counter is not None:
            gap = (counter - self._last_counter) & 0xF
            if gap == 0:
                self.stats["repeated_status"] += 1
                return  # frozen counter: not fresh
            self.stats["lost_status_frames"] += gap - 1
        self._last_counter = counter
        self._latest = sig
        self._latest_rx = self._received_at(msg)
        self._latest_fresh = True
        self.stats["status_frames"] += 1

    def _received_at(self, msg: Any) -> float:
        """When ``msg`` reached the host, on the driver's clock (module docstring)."""
        now = self.clock.now()
        stamp = float(getattr(msg, "timestamp", 0.0) or 0.0)
        if stamp <= 0.0:
            return now
        bus_now = getattr(self._bus, "timestamp_clock", None) or time.time
        age = bus_now() - stamp
        if not -MAX_FRAME_AGE_S <= age <= MAX_FRAME_AGE_S:
            return now  # a hardware clock not on the epoch: nothing to relate it to
        return now - max(age, 0.0)

    def _drain(self) -> None:
        import can

        try:
            for _ in range(MAX_DRAIN_FRAMES):
                if (msg := self._bus.recv(timeout=0.0)) is None:
                    break
                self._take(msg)
        except (can.CanError, OSError) as exc:
            raise DriverOperationError(f"CAN receive failed: {exc}") from None

    def _wait_status(self, deadline: float) -> None:
        """Wait until a fresh status frame arrives or ``deadline`` passes."""
        import can

        self._drain()
        try:
            while not self._latest_fresh:
                left = deadline - self.clock.now()
                if left <= 0:
                    return
                msg = self._bus.recv(timeout=left)
                if msg is not None:
                    self._take(msg)
        except (can.CanError, OSError) as exc:
            raise DriverOperationError(f"CAN receive failed: {exc}") from None

    # -- the Driver hooks --------------------------------------------------------------------
    def _set_output(self, on: bool) -> None:
        self._command["OutputEnable"] = 1 if on else 0
        self._send_command()
        self._enabled_at = self.clock.now() if on else math.inf

    def _set_current(self, amps: float) -> None:
        self._command["CurrentSetpoint"] = round(amps, 3)
        self._send_command()

    def _apply_current_limit(self, amps: float) -> None:
        self._command["CurrentLimit"] = min(round(amps, 3), 4.0)
        self._send_command()

    def _read(self) -> Sample:
        if self.clock.now() - self._last_sent >= KEEPALIVE_S:
            self._send_command()  # keep the board's watchdog fed even if the setpoint is held
        self._drain()
        # the newest status is used while it is younger than the timeout (a 100 Hz loop must
        # not block on the board's 10 ms frame phase); an older one waits for a fresh frame
        if self._latest is None or self.clock.now() - self._latest_rx > self.timeout:
            self._latest_fresh = False
            self._wait_status(self.clock.now() + self.timeout)
        now = self.clock.now()
        if self._latest is None or now - self._latest_rx > self.timeout:
            raise DriverTimeout(f"no fresh status frame (0x{self.status_id:03X}) from CAN node "
                                f"{self.node} within {self.timeout:g} s")
        self._latest_fresh = False
        s = self._latest
        code = int(s["ErrorCode"])
        if code:
            meaning = self._status_msg.get_signal_by_name("ErrorCode").choices or {}
            raise DeviceError(code, str(meaning.get(code, "board error")))
        if s["WatchdogTrip"] and self._enabled and self._latest_rx - self._enabled_at > 0.05:
            raise DriverOperationError(f"CAN node {self.node}: the board's watchdog turned the "
                                       "output off (commands stopped reaching it)")
        tc = float(s["ColdSideTemp"])
        if s["SensorFault"] or tc <= SNA_BELOW_C:
            tc = float("nan")
        # stamped when that status arrived, not now: a board that stopped streaming leaves the
        # last frame in use for up to the timeout, and a log must see how old its reading is
        return Sample(t=self._latest_rx, tc=tc, current=float(s["ActualCurrent"]),
                      extra={"t_sink": float(s["SinkTemp"]), "voltage": float(s["ActualVoltage"]),
                             "output_on": float(s["OutputOn"]),
                             "over_temp": float(s["OverTemp"])})

    def describe(self) -> dict[str, Any]:
        return {"driver": self.name, "interface": self.interface, "channel": self.channel,
                "node": self.node, "command_id": f"0x{self.command_id:03X}",
                "status_id": f"0x{self.status_id:03X}", "dbc": str(self.dbc or "tec_can.dbc"),
                "timeout_s": self.timeout, **self.stats}
