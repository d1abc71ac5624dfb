"""The serial transport the line-based drivers share (MeCom, ASCII): opening a device path or any
pyserial URL, the TCP tweak a ``socket://`` link needs, and the link bookkeeping
(:class:`SerialLink`). pyserial is imported here, lazily."""

from __future__ import annotations

import logging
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


class SerialLink:
    """The link bookkeeping MeCom and ASCII share, mixed in before :class:`Driver`: the open port
    ``_ser``, the receive buffer ``_rx`` and, once a read or write has failed, ``_link_lost``
    (every later request then fails at once with the first cause instead of timing out).
    ``link_name`` names the far end in the one-line errors."""

    link_name: str = "the board"
    port: str
    _ser: Any
    _rx: bytearray
    _link_lost: str | None

    def _open_link(self, baud: int, timeout: float, what: str) -> None:
        """Open the port with an empty input (whatever the board sent before is stale)."""
        self._ser = open_serial(self.port, baud, timeout, what)
        self._rx.clear()
        self._link_lost = None
        try:
            self._ser.reset_input_buffer()
        except Exception as exc:
            self._release()
            raise self._lost(exc) from None

    def _close_device(self) -> None:
        self._release()

    def _release(self) -> None:
        if self._ser is not None:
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
        try:
            self._ser.write(data)
        except Exception as exc:  # pyserial raises SerialException / OSError / timeouts
            raise self._lost(exc) from None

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
