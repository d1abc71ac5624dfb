"""The serial transport the line-based drivers share (MeCom, ASCII): opening a device path or any
pyserial URL, and the TCP tweak a ``socket://`` link needs. pyserial is imported here, lazily."""

from __future__ import annotations

import logging
from typing import Any

from tecctl.errors import DriverNotAvailable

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
