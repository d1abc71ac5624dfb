"""Scripted protocol tests over a real pyserial port (pymeasure's ``expected_protocol`` habit).

``script://NAME`` is a pyserial URL handler whose writes go to ``PEERS[NAME]``: either a
:class:`Script` of (command, reply) pairs — failing on any unexpected command and, at
:meth:`Script.assert_done`, on any pair left unused — or an emulator with ``feed(bytes)``.
The driver under test therefore runs its real serial code path, byte for byte.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import serial

PEERS: dict[str, Any] = {}


class Script:
    """(command, reply) pairs; a reply of None is a lost reply."""

    def __init__(self, pairs: list[tuple[bytes, bytes | None]]) -> None:
        self.pairs = list(pairs)
        self.used = 0
        self.mismatch: str | None = None

    def on_write(self, data: bytes, rx: bytearray) -> None:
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

    def assert_done(self) -> None:
        assert self.mismatch is None, self.mismatch
        assert self.used == len(self.pairs), f"{len(self.pairs) - self.used} pairs left unused"


class ScriptSerial(serial.SerialBase):  # type: ignore[misc]
    """``script://NAME``: writes go to ``PEERS[NAME]`` (a Script, or an emulator with feed())."""

    def open(self) -> None:
        self.peer = PEERS[self.portstr.split("://", 1)[1]]
        self._rx = bytearray()
        self.is_open = True

    def _reconfigure_port(self, *args: Any) -> None:
        pass

    def close(self) -> None:
        self.is_open = False

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        data = bytes(self._rx[:size])
        del self._rx[:size]
        return data

    def write(self, data: bytes) -> int:
        if isinstance(self.peer, Script):
            self.peer.on_write(bytes(data), self._rx)
        else:
            for out in self.peer.feed(bytes(data)):
                self._rx += out.data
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
