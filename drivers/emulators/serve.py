"""Carry a byte-stream board (MeCom, ASCII) over a loopback TCP port or a pseudo-terminal.

Both transports run one loop in a thread: wait up to ``tick_s`` for bytes, hand them to the board
(:meth:`feed`), send what it answers (sleeping first for a ``delay`` fault, as a busy
single-threaded board would), and call :meth:`tick` so the plant and the watchdog advance even
while the host is silent. TCP serves one client at a time, like a serial port; a ``disconnect``
fault closes the connection (TCP keeps listening, a pty is closed for good).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import tty
from typing import Protocol, Self

from tecctl_drivers.emulators.mecom_emu import Out

log = logging.getLogger(__name__)


class StreamBoard(Protocol):
    def feed(self, data: bytes) -> list[Out]: ...

    def tick(self) -> None: ...


class _Server:
    def __init__(self, board: StreamBoard, tick_s: float = 0.002) -> None:
        self.board = board
        self.tick_s = tick_s
        self.lock = threading.Lock()  # held while the board handles bytes (tests may inspect)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.disconnects = 0

    def start(self) -> Self:
        self._thread = threading.Thread(target=self.serve, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close()

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _pump(self, fd_read: int, read: object, write: object) -> bool:
        """Serve one connection until EOF, a disconnect fault or stop; True if it should end."""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd_read], [], [], self.tick_s)
            except (OSError, ValueError):
                return True
            with self.lock:
                self.board.tick()
            if not ready:
                continue
            try:
                data = read()  # type: ignore[operator]
            except OSError:
                return True
            if not data:
                return True
            with self.lock:
                outs = self.board.feed(data)
            for out in outs:
                if out.delay > 0 and self._stop.wait(out.delay):
                    return True
                if out.disconnect:
                    self.disconnects += 1
                    log.warning("fault: disconnecting the client")
                    return True
                if out.data:
                    try:
                        write(out.data)  # type: ignore[operator]
                    except OSError:
                        return True
        return True


class TcpServer(_Server):
    """Listen on ``host:port`` (0: a free port, see :attr:`port` and :attr:`url`)."""

    def __init__(self, board: StreamBoard, host: str = "127.0.0.1", port: int = 0,
                 tick_s: float = 0.002) -> None:
        super().__init__(board, tick_s)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, port))
        self._sock.listen(1)
        self.host, self.port = self._sock.getsockname()[:2]
        self.clients = 0

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._sock], [], [], self.tick_s * 5)
            except (OSError, ValueError):
                return
            if not ready:
                with self.lock:
                    self.board.tick()
                continue
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            self.clients += 1
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with conn:
                self._pump(conn.fileno(), lambda c=conn: c.recv(4096), conn.sendall)
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)

    def _close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.close()


class PtyServer(_Server):
    """A pseudo-terminal: clients open :attr:`path` as a serial port (baud is ignored)."""

    def __init__(self, board: StreamBoard, tick_s: float = 0.002) -> None:
        super().__init__(board, tick_s)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no CR/LF translation, no echo
        self.path = os.ttyname(self._slave)

    def serve(self) -> None:
        self._pump(self._master, lambda: os.read(self._master, 4096),
                   lambda d: os.write(self._master, d))
        self._close()

    def _close(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1
