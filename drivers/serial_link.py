"""The serial transport the line-based drivers share (MeCom, ASCII): opening a device path or any
pyserial URL, the TCP tweak a ``socket://`` link needs, and the link bookkeeping
(:class:`SerialLink`). pyserial is imported here, lazily."""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

from tecctl.errors import DriverNotAvailable, DriverOperationError

log = logging.getLogger(__name__)


def open_serial(port: str, baud: int, timeout: float, what: str = "port") -> Any:
    """Open ``port`` (``/dev/ttyUSB0``, ``socket://host:port``, ``loop://``, ``rfc2217://…``) at
    ``baud``, 8N1. Reads poll in short slices (≤ 50 ms) so a request timeout can be enforced by
    the caller; a port that cannot be opened is :class:`DriverNotAvailable` with one line."""
    try:
        import serial
    except ImportError as exc:  # pragma: no cover - pyserial is a dependency
        raise DriverNotAvailable(f"pyserial is not installed: {exc}") from exc
    try:
        ser = serial.serial_for_url(port, baudrate=baud, bytesize=8, parity="N", stopbits=1,
                                    timeout=min(timeout, 0.05), write_timeout=max(timeout, 1.0))
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DriverNotAvailable(f"cannot open {what} {port}: {exc}") from None
    _no_delay(ser)
    return ser


def _no_delay(ser: Any) -> None:
    """Turn Nagle off on a ``socket://`` port: pyserial leaves it on, and a command followed by a
    query would then wait for the peer's delayed ACK (~40 ms) on every cycle."""
    sock = getattr(ser, "_socket", None)
    if sock is not None:
        import socket

        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:  # not a TCP socket
            log.debug("TCP_NODELAY: %s", exc)


@dataclass
class _SharedPort:
    """One open port that several drivers in this process use (modules at their own addresses
    on one RS-485 line): the port, its one receive buffer, its speed and how many hold it."""

    ser: Any
    rx: bytearray
    baud: int
    users: int = 0


#: open shared ports by their name; a driver's transactions on one are never concurrent (a
#: station sweeps one bus from one thread, :mod:`tecctl.station_sweep`)
_SHARED: dict[str, _SharedPort] = {}
_SHARED_LOCK = threading.Lock()


class SerialLink:
    """The link bookkeeping MeCom and ASCII share, mixed in before :class:`Driver`: the open port
    ``_ser``, the receive buffer ``_rx`` and, once a read or write has failed, ``_link_lost``
    (every later request then fails at once with the first cause instead of timing out).
    ``link_name`` names the far end in the one-line errors.

    ``share_port``: drivers of an addressed bus (MeCom) that open the same port in one process
    share it — one open port and one receive buffer, closed when the last of them closes —
    so several modules at their own addresses on one RS-485 line each have a driver."""

    link_name: str = "the board"
    share_port: bool = False
    #: when the board acted on the last request written (the driver's clock): once its last
    #: byte had arrived at the line's baud — the instant it took a reading or applied a command
    acted_at: float = math.nan
    port: str
    baud: int
    clock: Any
    _ser: Any
    _rx: bytearray
    _link_lost: str | None
    _shared: bool = False

    def _open_link(self, baud: int, timeout: float, what: str) -> None:
        """Open the port with an empty input (whatever the board sent before is stale)."""
        if self.share_port:
            with _SHARED_LOCK:
                held = _SHARED.get(self.port)
                if held is not None:
                    if held.baud != baud:
                        raise DriverNotAvailable(
                            f"{what} {self.port} is open at {held.baud} baud for another "
                            f"module on the bus; this one asks for {baud}")
                    held.users += 1
                    self._ser, self._rx, self._shared = held.ser, held.rx, True
                    self._link_lost = None
                    return
        self._ser = open_serial(self.port, baud, timeout, what)
        self._rx.clear()
        self._link_lost = None
        try:
            self._ser.reset_input_buffer()
        except Exception as exc:
            self._release()
            raise self._lost(exc) from None
        if self.share_port:
            with _SHARED_LOCK:
                _SHARED[self.port] = _SharedPort(self._ser, self._rx, baud, users=1)
                self._shared = True

    def _close_device(self) -> None:
        self._release()

    def _release(self) -> None:
        if self._ser is None:
            return
        if self._shared:
            self._shared = False
            with _SHARED_LOCK:
                held = _SHARED.get(self.port)
                if held is not None and held.ser is self._ser:
                    held.users -= 1
                    if held.users > 0:  # another module on the bus still uses it
                        self._ser = None
                        self._rx = bytearray()
                        return
                    del _SHARED[self.port]
        try:
            self._ser.close()
        except Exception as exc:  # closing a dead link must not mask the real error
            log.debug("closing %s: %s", self.port, exc)
        self._ser = None

    def _lost(self, exc: BaseException) -> DriverOperationError:
        # one line whatever the OS or pyserial put in the message
        self._link_lost = " ".join(str(exc).split()) or type(exc).__name__
        return DriverOperationError(f"link to {self.link_name} on {self.port} lost: "
                                    f"{self._link_lost}")

    def _write_bytes(self, data: bytes) -> None:
        if self._link_lost is not None or self._ser is None:
            raise DriverOperationError(f"link to {self.link_name} on {self.port} lost: "
                                       f"{self._link_lost or 'port closed'}")
        self.acted_at = self.clock.now() + len(data) * 10 / self.baud  # 8N1: 10 bits a byte
        try:
            self._ser.write(data)
        except Exception as exc:  # pyserial raises SerialException / OSError / timeouts
            raise self._lost(exc) from None

    def _command_landing_time(self) -> float:
        """The set-current request's last byte on the board (its reply comes after)."""
        return self.acted_at

    def _in_waiting(self) -> int:
        """Bytes the port holds; an unplugged USB adapter fails here (the ioctl's OSError)."""
        try:
            return int(self._ser.in_waiting)
        except Exception as exc:
            raise self._lost(exc) from None

    def _read_chunk(self, size: int) -> None:
        """Append up to ``size`` bytes (what arrives within the port's read slice) to ``_rx``."""
        try:
            self._rx += self._ser.read(size)
        except Exception as exc:
            raise self._lost(exc) from None
