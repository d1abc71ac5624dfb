"""Every emulated board on a virtual clock, wired to its driver without sockets, threads or sleeps.

A :class:`Rig` is one emulated board and the link to it:

- MeCom and ASCII: the emulator behind a ``script://NAME`` pyserial port (:mod:`scripted_port`),
  sharing the driver's clock;
- CAN: the emulator on a python-can ``virtual`` bus, reached by the driver through the
  ``tecctl-clocked`` python-can interface (:class:`ClockedBus`, registered by
  :func:`virtual_links`). The board keeps its own clock, which the bus runs up to the driver's at
  every send and receive — a status frame at every 10 ms instant in between, as a free-running
  board streams them — so fault schedules that count frames fire where they would in real time.

Time only passes when the driver sleeps on its clock or blocks on a read, so a fault at request
(or frame) N fires at request N and a timeout is the driver's timeout, whatever the machine's load.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import can
import can.interfaces
import can.util
import pytest
from scripted_port import PEERS, BoardLink, script_urls

from tecctl.clock import VirtualClock
from tecctl_drivers.base import Driver
from tecctl_drivers.emulators import ascii_emu, can_emu, mecom_emu
from tecctl_drivers.emulators.board import FaultPlan, PlantBoard
from tecctl_drivers.registry import get_driver_class

CLOCKED_INTERFACE = "tecctl-clocked"
CAN_LINKS: dict[str, CanLink] = {}
_names = (f"tecctl-rig-{k}" for k in itertools.count())


class CanLink:
    """The CAN wire between the host's clock and a board on its own clock."""

    def __init__(self, board: can_emu.CanBoard, host: VirtualClock, board_clock: VirtualClock
                 ) -> None:
        self.board = board
        self.host = host
        self.board_clock = board_clock
        self.lost: str | None = None

    def unplug(self, reason: str = "Network is down [Error Code 100]") -> None:
        """Pull the adapter (the default is what socketcan reports for a downed interface)."""
        self.lost = reason

    def check(self) -> None:
        if self.lost is not None:
            raise can.CanOperationError(self.lost)

    def sync(self) -> None:
        """Run the board up to the host's present, sending every status frame due on the way."""
        while self.board.next_status_due <= self.host.now():
            self.board_clock.sleep_until(self.board.next_status_due)
            self.board.poll()
        self.board_clock.sleep_until(self.host.now())
        self.board.poll()

    def settle(self, seconds: float) -> None:
        self.host.sleep_until(self.host.now() + seconds)
        self.sync()


class ClockedBus(can.BusABC):
    """``can.Bus(interface="tecctl-clocked", channel=NAME)``: a python-can virtual bus whose
    blocking receive waits in virtual time, running the board of ``CAN_LINKS[NAME]``."""

    def __init__(self, channel: str, can_filters: Any = None, **kwargs: Any) -> None:
        self.link = CAN_LINKS[channel]
        self._inner = can.Bus(interface="virtual", channel=channel)
        super().__init__(channel=channel, can_filters=can_filters)
        self.channel_info = f"virtual-clock bus {channel}"
        # frames carry the board's send time on the shared virtual epoch: the driver dates a
        # status by it (as by a real adapter's reception timestamp on the wall clock)
        self.timestamp_clock = self.link.host.now

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.link.check()
        self.link.sync()
        self._inner.send(msg)
        self.link.board.poll()  # the board takes the frame at once

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if timeout is None:
            raise AssertionError("a receive without timeout would wait forever in virtual time")
        self.link.check()
        clock = self.link.host
        deadline = clock.now() + timeout
        while True:
            self.link.sync()
            while (msg := self._inner.recv(timeout=0.0)) is not None:
                if self._matches_filters(msg):
                    return msg
            if clock.now() >= deadline:
                return None
            clock.sleep_until(min(deadline, self.link.board.next_status_due))

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


@contextmanager
def virtual_links() -> Iterator[None]:
    """Register ``script://`` with pyserial and ``tecctl-clocked`` with python-can."""
    # python-can reads its "can.interface" entry points once, at import, into BACKENDS and the
    # frozen VALID_INTERFACES: a test-only interface is added to both
    valid = can.util.VALID_INTERFACES
    can.interfaces.BACKENDS[CLOCKED_INTERFACE] = (__name__, "ClockedBus")
    can.util.VALID_INTERFACES = valid | {CLOCKED_INTERFACE}
    try:
        with script_urls():
            yield
    finally:
        can.interfaces.BACKENDS.pop(CLOCKED_INTERFACE, None)
        can.util.VALID_INTERFACES = valid


@dataclass
class Rig:
    """One emulated board of ``kind`` and its link. ``clock`` is the host's (give it to the
    driver); ``plant`` the board's output stage and module; ``board`` its protocol object."""

    kind: str
    name: str
    clock: VirtualClock
    plant: PlantBoard
    board: Any
    link: BoardLink | CanLink

    @property
    def driver_options(self) -> dict[str, Any]:
        if self.kind == "can":
            return {"interface": CLOCKED_INTERFACE, "channel": self.name}
        return {"port": f"script://{self.name}"}

    @property
    def cli_options(self) -> list[str]:
        return [f"--{k}={v}" for k, v in self.driver_options.items()]

    def driver(self, **kw: Any) -> Driver:
        """A closed driver for this board on the host's clock."""
        driver: Driver = get_driver_class(self.kind)(clock=self.clock, **self.driver_options,
                                                     **kw)
        return driver

    def drive_the_cli(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """Make the CLI's ``--driver KIND`` run on this rig's clock (the CLI gives a board
        driver no clock, so its constructor's default is what it gets)."""
        cls = get_driver_class(self.kind)
        monkeypatch.setitem(cls.__init__.__kwdefaults__, "clock", self.clock)

    def settle(self, seconds: float) -> None:
        """Let ``seconds`` pass with the host silent (the board's watchdog runs)."""
        self.link.settle(seconds)

    def unplug(self) -> None:
        self.link.unplug()

    def output_live(self) -> bool:
        """Whether the board's output stage is on or drives any current."""
        return self.plant.output_on or self.plant.applied_current() != 0.0

    def close(self) -> None:
        if isinstance(self.link, CanLink):
            CAN_LINKS.pop(self.name, None)
            self.board.bus.shutdown()
        else:
            PEERS.pop(self.name, None)


def make_rig(kind: str, *, faults: Sequence[str] = (), fault_delay: float = 0.5,
             watchdog: float | None = None, module: str | None = None, noise: bool = True,
             seed: int = 0, preset: str = "paper", leads: str = "normal",
             initial_tc: float | None = None) -> Rig:
    """An emulated ``kind`` board (mecom, ascii, can) with ``faults`` (``--fault`` specs); the
    watchdog defaults to the emulator's (1 s serial, 0.5 s CAN). ``leads``, ``initial_tc``:
    :class:`PlantBoard`'s (a module wired the wrong way round, its idle temperature)."""
    clock = VirtualClock()
    name = next(_names)
    if watchdog is None:
        watchdog = 0.5 if kind == "can" else 1.0
    board_clock = VirtualClock() if kind == "can" else clock
    plant = PlantBoard(preset=preset, module=module, seed=seed, clock=board_clock,
                       watchdog_s=watchdog, noise=noise, leads=leads, initial_tc=initial_tc)
    link: BoardLink | CanLink
    if kind == "can":
        plan = FaultPlan.parse(list(faults), can_emu.SUPPORTED_FAULTS, fault_delay)
        board: Any = can_emu.CanBoard(can.Bus(interface="virtual", channel=name,
                                              preserve_timestamps=True), plant,
                                      faults=plan)
        link = CAN_LINKS[name] = CanLink(board, clock, board_clock)
    else:
        emu = {"mecom": mecom_emu, "ascii": ascii_emu}[kind]
        plan = FaultPlan.parse(list(faults), emu.SUPPORTED_FAULTS, fault_delay)
        board = (mecom_emu.MeComBoard(plant, faults=plan) if kind == "mecom"
                 else ascii_emu.ArroyoBoard(plant, faults=plan))
        link = PEERS[name] = BoardLink(board)
    return Rig(kind, name, clock, plant, board, link)


@contextmanager
def rig(kind: str, **kw: Any) -> Iterator[Rig]:
    r = make_rig(kind, **kw)
    try:
        yield r
    finally:
        r.close()

