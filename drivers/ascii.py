"""Line-protocol TEC sources (Arroyo TECSource family and look-alikes) in current mode.

The protocol is a **table**, not code: :file:`arroyo.toml` (shipped in this package) names the
command strings, the serial settings and the error codes; a similar SCPI-like board needs a new
table (``table="path/to/board.toml"`` or a dict), not a new driver.

Set commands get no reply; queries get one line. A line protocol has no sequence numbers or CRC,
so after a lost or unparsable reply the driver **resynchronises** before retrying: it flushes its
input, sends the identification query and discards lines until the identification comes back
(the board answers in order, so everything stale is behind it), then reads the board's error
queue — a non-zero code is a :class:`~tecctl.errors.DeviceError`. Only then is the query retried,
at most ``retries`` times, then :class:`~tecctl.errors.DriverTimeout`. A garbled digit that still
reads as a number cannot be detected on such a link; junk that does not parse is.

Reply timeouts run on the driver's clock (the monotonic clock unless one is injected).

pyserial is imported lazily, inside :meth:`AsciiDriver._open_device`.
"""

from __future__ import annotations

import logging
import re
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from tecctl.clock import Clock
from tecctl.driver import Driver, Limits, Sample
from tecctl.errors import (
    ConfigError,
    DeviceError,
    DriverInitError,
    DriverNotAvailable,
    DriverOperationError,
    DriverTimeout,
)
from tecctl_drivers.serial_link import SerialLink

log = logging.getLogger(__name__)

REQUIRED = ("identify", "current_mode", "set_current", "read_temperature", "read_current",
            "output", "current_limit")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf)", re.IGNORECASE)
MAX_LINE = 256


class ReplyError(DriverOperationError):
    """A reply line that does not parse as what the query asks for."""


def load_table(table: str | Path | dict[str, Any]) -> dict[str, Any]:
    """A command table: a dict, a TOML path, or the name of a table shipped in this package."""
    if isinstance(table, dict):
        data = dict(table)
    else:
        from tecctl.inputs import parse_toml, read_text

        path = Path(table)
        try:
            if path.suffix == ".toml" or path.exists():
                text = read_text(path, "ASCII command table")
            else:
                text = resources.files("tecctl_drivers").joinpath(f"{table}.toml").read_text()
            data = parse_toml(text, str(table))
        except (OSError, ConfigError) as exc:
            raise ConfigError(f"cannot load ASCII command table {table!r}: {exc}") from None
    cmds = data.get("commands", {})
    missing = [k for k in REQUIRED if k not in cmds] if isinstance(cmds, dict) else REQUIRED
    if missing:
        raise ConfigError(f"ASCII command table lacks {', '.join(missing)}")
    from tecctl.inputs.documents import AsciiTableDoc
    from tecctl.inputs.schema import validate

    validate(AsciiTableDoc, data, f"ASCII command table {table if not isinstance(table, dict) else ''}".rstrip())
    data.setdefault("terminator", "\n")
    data.setdefault("reply_terminator", "\n")
    data.setdefault("encoding", "ascii")
    data["errors"] = {int(k): str(v) for k, v in data.get("errors", {}).items()}
    return data


def parse_number(line: str) -> float:
    """A reply that must be one number (``nan``/``inf`` parse; the base driver trips on them)."""
    text = line.strip()
    if not _NUMBER.fullmatch(text):
        raise ReplyError(f"not a number: {line!r}")
    return float(text)


def parse_error_code(line: str) -> int:
    """The first code of an error-queue reply (``0``, ``102``, ``102,"out of range"``)."""
    head = line.strip().split(",", 1)[0].strip()
    if not re.fullmatch(r"[+-]?\d{1,6}", head):
        raise ReplyError(f"not an error code: {line!r}")
    return int(head)


#: what :meth:`AsciiDriver.cycle_cost_s` assumes of a reply (characters before the terminator)
#: and of the board's response latency (s) per query
REPLY_BYTES = 8
BOARD_LATENCY_S = 0.001


class AsciiDriver(SerialLink, Driver):
    """A SCPI-like TEC source driven in constant-current mode.

    :param port: serial device or pyserial URL (required).
    :param baud: serial speed (the table's, 38400 for Arroyo, when None).
    :param timeout: seconds to wait for each reply line.
    :param retries: resynchronise-and-retry rounds after a lost or unparsable reply.
    :param table: the command table (a name shipped here, a TOML path or a dict).
    """

    name: ClassVar[str] = "ascii"
    description: ClassVar[str] = "Arroyo-style SCPI TEC sources (line-based serial)"
    link_name = "the TEC source"

    def __init__(self, *, port: str | None = None, baud: int | None = None,
                 timeout: float = 0.25, retries: int = 2,
                 table: str | Path | dict[str, Any] = "arroyo", limits: Limits | None = None,
                 clock: Clock | None = None, polarity: str = "normal") -> None:
        super().__init__(limits=limits, timeout=timeout, clock=clock, polarity=polarity)
        if not port:
            raise DriverNotAvailable("the ascii driver needs --port (a device or a pyserial URL)")
        if retries < 0:
            raise ValueError("retries must be >= 0")
        self.table = load_table(table)
        self.cmd: dict[str, str] = self.table["commands"]
        self.port = port
        self.baud = baud or int(self.table.get("baud", 38400))
        self.retries = retries
        self._enc = str(self.table["encoding"])
        self._term = str(self.table["terminator"]).encode(self._enc)
        self._rterm = str(self.table["reply_terminator"]).encode(self._enc)
        self._ser: Any = None
        self._rx = bytearray()
        self._link_lost: str | None = None
        self.identification = ""
        self.stats = {"queries": 0, "retried": 0, "resyncs": 0}

    # -- transport ---------------------------------------------------------------------------
    def _open_device(self) -> None:
        self._open_link(self.baud, self.timeout, "port")
        try:
            self.identification = self._query(self.cmd["identify"], lambda s: s.strip())
            if not self.identification:
                raise DriverInitError(f"empty identification from {self.port}")
            if "clear" in self.cmd:
                self._send(self.cmd["clear"])
            self._send(self.cmd["output"].format(on=0))
            self._send(self.cmd["current_mode"])
            self._send(self.cmd["set_current"].format(amps=0.0))
            self._check_errors()
        except DriverTimeout as exc:
            self._release()
            raise DriverInitError(f"no TEC source answers on {self.port}: {exc}") from None
        except BaseException:
            self._release()
            raise

    def _send(self, command: str) -> None:
        self._write_bytes(command.encode(self._enc) + self._term)

    def _read_line(self, deadline: float) -> str | None:
        while True:
            end = self._rx.find(self._rterm)
            if end >= 0:
                raw = bytes(self._rx[:end])
                del self._rx[:end + len(self._rterm)]
                try:
                    return raw.decode(self._enc).rstrip("\r")
                except UnicodeDecodeError:
                    raise ReplyError(f"undecodable reply {raw!r}") from None
            if len(self._rx) > MAX_LINE:
                self._rx.clear()
                raise ReplyError("over-long reply line")
            if self.clock.now() >= deadline:
                return None
            self._read_chunk(max(1, min(self._in_waiting(), MAX_LINE)))

    def _flush_input(self) -> None:
        self._rx.clear()
        try:
            self._ser.reset_input_buffer()
        except Exception as exc:
            raise self._lost(exc) from None

    def _resync(self) -> bool:
        """Realign replies with queries: send the identification query, drop lines until it
        comes back. True when aligned."""
        self.stats["resyncs"] += 1
        self._flush_input()
        self._send(self.cmd["identify"])
        deadline = self.clock.now() + 2 * self.timeout
        while True:
            try:
                line = self._read_line(deadline)
            except ReplyError:
                continue
            if line is None:
                return False
            if line.strip() == self.identification:
                return True

    def _check_errors(self) -> None:
        """Read the board's error queue; a non-zero code raises :class:`DeviceError`."""
        q = self.cmd.get("error_query")
        if not q:
            return
        code = self._query(q, parse_error_code, check_queue=False)
        if code != 0:
            raise DeviceError(code, self.table["errors"].get(code, "device error"))

    def _query(self, command: str, parse: Any, check_queue: bool = True) -> Any:
        """Send a query and parse its reply line, resynchronising and retrying (bounded)."""
        self.stats["queries"] += 1
        last = "no reply"
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retried"] += 1
                if self._resync() and check_queue:
                    self._check_errors()
            self._send(command)
            try:
                line = self._read_line(self.clock.now() + self.timeout)
                if line is None:
                    last = f"no reply within {self.timeout:g} s"
                    continue
                # a link faster than its baud: the board acted no later than its reply came
                self.acted_at = min(self.acted_at, self.clock.now())
                return parse(line)
            except ReplyError as exc:
                last = str(exc)
                log.debug("%s: %s (try %d)", command, exc, attempt + 1)
        raise DriverTimeout(f"{command!r}: no valid reply after {self.retries + 1} tries ({last})")

    # -- the Driver hooks --------------------------------------------------------------------
    def _set_output(self, on: bool) -> None:
        self._send(self.cmd["output"].format(on=1 if on else 0))

    def _set_current(self, amps: float) -> None:
        self._send(self.cmd["set_current"].format(amps=amps))

    def _apply_current_limit(self, amps: float) -> None:
        self._send(self.cmd["current_limit"].format(amps=amps))
        self._check_errors()

    def _read(self) -> Sample:
        tc = self._query(self.cmd["read_temperature"], parse_number)
        t = self.acted_at  # when the board took the reading, not when its reply arrived
        current = self._query(self.cmd["read_current"], parse_number)
        return Sample(t=t, tc=tc, current=current)

    def cycle_cost_s(self) -> float:
        """Two queries (temperature, current) and one unanswered command (set current) at
        10 bits a byte; each reply costed as :data:`REPLY_BYTES` (a number and its terminator,
        e.g. ``25.1234\\n``) plus the board's :data:`BOARD_LATENCY_S`."""
        sent = sum(len(c.encode(self._enc)) + len(self._term) for c in (
            self.cmd["read_temperature"], self.cmd["read_current"],
            self.cmd["set_current"].format(amps=-1.2345)))
        line_bytes = sent + 2 * (REPLY_BYTES + len(self._rterm))
        return line_bytes * 10 / self.baud + 2 * BOARD_LATENCY_S

    def describe(self) -> dict[str, Any]:
        return {"driver": self.name, "port": self.port, "baud": self.baud,
                "table": self.table.get("name", "custom"), "identification": self.identification,
                "timeout_s": self.timeout, "retries": self.retries, **self.stats}

