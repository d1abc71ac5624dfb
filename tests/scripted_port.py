"""Scripted protocol tests over a real pyserial port (pymeasure's ``expected_protocol`` habit).

``script://NAME`` is a pyserial URL handler whose far end is ``PEERS[NAME]``: either a
:class:`Script` of (command, reply) pairs — failing on any unexpected command and, at
:meth:`Script.assert_done`, on any pair left unused — or a :class:`BoardLink` to an emulated
board. The driver under test therefore runs its real serial code path, byte for byte.

Time is virtual: a read that finds fewer bytes than it asks for blocks, as a real port does, for
the port's read timeout — here by advancing the peer's clock (which is also the driver's), so a
lost reply times out, a ``delay`` fault's reply arrives late and the board's watchdog runs,
without a sleep and whatever the machine's load.
"""

from __future__ import annotations

import sys
import types
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import serial

from tecctl.clock import Clock

PEERS: dict[str, Any] = {}


class Script:
    """(command, reply) pairs; a reply of None is a lost reply. ``clock`` (shared with the
    driver) runs on while the driver waits for a reply that does not come."""

    def __init__(self, pairs: list[tuple[bytes, bytes | None]], clock: Clock | None = None
                 ) -> None:
        self.pairs = list(pairs)
        self.clock = clock
        self.used = 0
        self.mismatch: str | None = None

    def connect(self) -> None:
        pass

    def write(self, data: bytes, rx: bytearray) -> None:
        if self.used >= len(self.pairs):
            self.mismatch = f"unexpected extra command {data!r}"
            raise AssertionError(self.mismatch)
        want, reply = self.pairs[self.used]
        if data != want:
            self.mismatch = f"command {self.used}: sent {data!r}, script expects {want!r}"
            raise AssertionError(self.mismatch)
        self.used += 1
        if reply is not None:
            rx += reply

    def fill(self, rx: bytearray, size: int, timeout: float) -> None:
        if len(rx) < size and self.clock is not None:
            self.clock.sleep_until(self.clock.now() + timeout)

    def assert_done(self) -> None:
        assert self.mismatch is None, self.mismatch
        assert self.used == len(self.pairs), f"{len(self.pairs) - self.used} pairs left unused"


class BoardLink:
    """The wire to an emulated byte-stream board (``MeComBoard``, ``ArroyoBoard``) on the board's
    clock, which the driver shares.

    What the TCP server of :mod:`tecctl_drivers.emulators.serve` does in real time, done in
    virtual time: each reply is due when the board sends it (a ``delay`` fault holds it and
    everything behind it, as a busy single-threaded board would); a ``disconnect`` fault or
    :meth:`unplug` breaks the link (every later read or write raises, as pyserial's socket port
    does); a new connection after a ``disconnect`` works again, as the TCP server accepts the next
    client, while an unplugged cable stays unplugged; the board ticks (plant, watchdog) whenever
    the host touches the port or waits on it.
    """

    def __init__(self, board: Any, clock: Clock | None = None) -> None:
        self.board = board
        # a line of several boards (MeComLine) shares one clock, given here
        self.clock: Clock = clock or board.board.clock
        self.pending: deque[tuple[float, bytes]] = deque()
        self.lost: str | None = None
        self._hung_up = False  # the board closed the connection (a disconnect fault)

    def unplug(self, reason: str = "device reports readiness to read but returned no data "
                                   "(device disconnected or multiple access on port?)") -> None:
        """Pull the cable (the default reason is pyserial's own message for a vanished tty)."""
        self.lost, self._hung_up = reason, False

    def connect(self) -> None:
        self.pending.clear()  # replies in flight to an earlier connection are gone
        if self._hung_up:
            self.lost, self._hung_up = None, False

    def _check(self) -> None:
        if self.lost is not None:
            raise serial.SerialException(self.lost)

    def write(self, data: bytes, rx: bytearray) -> None:
        self._check()
        self.board.tick()
        due = self.clock.now()
        for out in self.board.feed(data):
            if out.disconnect:
                self.lost, self._hung_up = "socket disconnected", True
                return
            due = max(due, self.pending[-1][0] if self.pending else due) + out.delay
            if out.data:
                self.pending.append((due, out.data))
        self._deliver(rx)

    def _deliver(self, rx: bytearray) -> None:
        now = self.clock.now()
        while self.pending and self.pending[0][0] <= now:
            rx += self.pending.popleft()[1]

    def fill(self, rx: bytearray, size: int, timeout: float) -> None:
        """Block (in virtual time) until ``size`` bytes are in ``rx`` or ``timeout`` passes."""
        self._check()
        deadline = self.clock.now() + timeout
        self._deliver(rx)
        while len(rx) < size and self.clock.now() < deadline:
            nxt = self.pending[0][0] if self.pending else deadline
            self.clock.sleep_until(min(nxt, deadline))
            self.board.tick()
            self._deliver(rx)

    def settle(self, seconds: float) -> None:
        """Let ``seconds`` pass with the host silent (the board's watchdog runs)."""
        self.clock.sleep_until(self.clock.now() + seconds)
        self.board.tick()


class ScriptSerial(serial.SerialBase):  # type: ignore[misc]
    """``script://NAME``: the far end is ``PEERS[NAME]`` (a Script or a BoardLink)."""

    def open(self) -> None:
        self.peer = PEERS[self.portstr.split("://", 1)[1]]
        self.peer.connect()
        self._rx = bytearray()
        self.is_open = True

    def _reconfigure_port(self, *args: Any) -> None:
        pass

    def close(self) -> None:
        self.is_open = False

    @property
    def in_waiting(self) -> int:
        if isinstance(self.peer, BoardLink):
            self.peer._check()
            self.peer._deliver(self._rx)
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise serial.PortNotOpenError()
        if self.timeout is None:  # pyserial: block until size bytes; in virtual time: forever
            raise AssertionError("a script:// port needs a read timeout")
        self.peer.fill(self._rx, size, self.timeout)
        data = bytes(self._rx[:size])
        del self._rx[:size]
        return data

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise serial.PortNotOpenError()
        self.peer.write(bytes(data), self._rx)
        return len(data)

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        pass


@contextmanager
def script_urls() -> Iterator[None]:
    """Register the ``script://`` scheme with pyserial for the duration."""
    pkg = types.ModuleType("tecctl_test_script_urls")
    mod = types.ModuleType("tecctl_test_script_urls.protocol_script")
    mod.Serial = ScriptSerial  # type: ignore[attr-defined]
    sys.modules[pkg.__name__], sys.modules[mod.__name__] = pkg, mod
    serial.protocol_handler_packages.append(pkg.__name__)
    try:
        yield
    finally:
        serial.protocol_handler_packages.remove(pkg.__name__)
