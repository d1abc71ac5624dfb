"""Carry a byte-stream board (MeCom, ASCII) over a loopback TCP port or a pseudo-terminal.

Both transports run one loop in a thread: wait up to ``tick_s`` for bytes, hand them to the board
(:meth:`feed`), send what it answers (sleeping first for a ``delay`` fault, as a busy
single-threaded board would), and call :meth:`tick` so the plant and the watchdog advance even
while the host is silent. TCP serves one client at a time, like a serial port; a ``disconnect``
fault closes the connection (TCP keeps listening, a pty is closed for good).

**Line time.** Loopback TCP and a pty carry bytes instantly, which would hide what a real serial
line costs. With ``baud`` set, each reply is held back by what the wire would take: the bytes of
the request that produced it and of the reply itself at 10 bits a byte (8N1), plus
``latency_s``, the board's own response time (:data:`BOARD_LATENCY_S`, 1 ms, by default). The
host then sees a reply no earlier than a real board on a real line of that speed would give it.
``baud=None`` keeps the instant link (the unit tests' default). Several boards on one line
(:class:`~tecctl_drivers.emulators.mecom_emu.MeComLine`) share that line's time: a request for
an address no board has occupies the line for its bytes and gets no reply.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
import tty
from typing import Protocol, Self

from tecctl_drivers.emulators.mecom_emu import Out

log = logging.getLogger(__name__)

#: the stated response latency of an emulated board (s): request parsed, reply formatted
BOARD_LATENCY_S = 0.001
BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit


def line_time_s(n_bytes: int, baud: int | None) -> float:
    """Seconds ``n_bytes`` take on a ``baud`` 8N1 line (0 for an instant link, ``baud=None``)."""
    return 0.0 if baud is None else n_bytes * BITS_PER_BYTE / baud


class StreamBoard(Protocol):
    def feed(self, data: bytes) -> list[Out]: ...

    def tick(self) -> None: ...


class _Server:
    def __init__(self, board: StreamBoard, tick_s: float = 0.002, baud: int | None = None,
                 latency_s: float = BOARD_LATENCY_S) -> None:
        if baud is not None and not baud > 0:
            raise ValueError(f"baud must be positive, got {baud}")
        if not latency_s >= 0:
            raise ValueError(f"latency must be >= 0 s, got {latency_s}")
        self.board = board
        self.tick_s = tick_s
        self.baud = baud
        self.latency_s = latency_s if baud is not None else 0.0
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
        # the line is busy until this instant (time.monotonic()): a request's bytes occupy it
        # from their arrival, a reply after them, the board's latency between; a frame no board
        # answers (another address on a shared line) took its line time too, charged to nobody
        line_free = 0.0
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
            arrived = time.monotonic()
            line_free = max(line_free, arrived) + line_time_s(len(data), self.baud)
            # a board acts on a request (takes its reading, applies its command) once the
            # request's last byte is in, as a real one does: not when the first byte is
            if line_free > arrived and self._stop.wait(line_free - arrived):
                return True
            with self.lock:
                outs = self.board.feed(data)
            for out in outs:
                wait = out.delay
                if out.data and self.baud is not None:
                    # the request had to arrive, the board to answer, the reply to travel
                    line_free += self.latency_s + line_time_s(len(out.data), self.baud)
                    wait += max(0.0, line_free - time.monotonic())
                if wait > 0 and self._stop.wait(wait):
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
                 tick_s: float = 0.002, baud: int | None = None,
                 latency_s: float = BOARD_LATENCY_S) -> None:
        super().__init__(board, tick_s, baud, latency_s)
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
    """A pseudo-terminal: clients open :attr:`path` as a serial port (the client's baud setting
    is ignored by a pty; the line time is the server's ``baud``)."""

    def __init__(self, board: StreamBoard, tick_s: float = 0.002, baud: int | None = None,
                 latency_s: float = BOARD_LATENCY_S) -> None:
        super().__init__(board, tick_s, baud, latency_s)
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
