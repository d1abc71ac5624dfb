"""What every emulated board shares: the plant behind an output stage, a watchdog, and faults.

The plant runs on an injected clock (:class:`tecctl.clock.MonotonicClock` when serving a real
client, a :class:`~tecctl.clock.VirtualClock` in tests), integrated up to ``clock.now()`` with the
applied current held in between — the same zero-order hold as the ``sim`` driver.

Faults (``--fault SPEC``), one spec per switch::

    NAME            fire once at the default request number (50)
    NAME@N          fire once at the N-th request the board receives (1-based)
    NAME@N+         fire at the N-th request and at every request after it
    NAME@Ts         fire once at the first request T seconds after the first request

=============  ==================================================================================
drop           the board executes the request but its reply is lost
badcrc         the reply's CRC is wrong (MeCom only; on CAN a bad-CRC frame never arrives: drop)
garble         some reply characters are replaced by junk
delay          the reply comes late (``delay_s``, default 0.5 s: past a typical request timeout)
errorN         the board answers with device error code N (MeCom 1-9, ASCII/CAN their codes)
nan            the temperature sensor fails: NaN from then on (latched)
range          the temperature reads out of range (120 °C) from then on (latched)
frozen         the temperature sensor comes off the module: it reads the value it had from then
               on (latched), whatever the module does
disconnect     the link drops (socket or pty closed; CAN node goes silent)
stuck          (CAN) the board repeats its last status frame with a frozen counter
=============  ==================================================================================

Besides the faults, a board can be wired with its module's leads reversed (``leads="reversed"``,
``tecctl emulate --leads reversed``): the output stage drives and reports its current as
commanded, but through the module it flows the other way (a positive current cools).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field

from tecctl.clock import Clock, MonotonicClock
from tecctl.errors import ConfigError
from tecctl.plant.module import build_module

log = logging.getLogger(__name__)

FAULT_NAMES = ("drop", "badcrc", "garble", "delay", "error", "nan", "range", "frozen",
               "disconnect", "stuck")
LATCHED = frozenset({"nan", "range", "frozen"})
LEADS = ("normal", "reversed")
DEFAULT_AT = 50
OUT_OF_RANGE_C = 120.0

_SPEC = re.compile(r"^(?P<name>[a-z]+?)(?P<code>\d+)?(?:@(?P<at>\d+(?:\.\d*)?)(?P<s>s)?"
                   r"(?P<rep>\+)?)?$")


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``name`` (see the module table), its error ``code`` for ``error``,
    and when: at request number ``at`` or ``at_s`` seconds after the first request;
    ``repeat`` keeps it firing on every later request."""

    name: str
    code: int | None = None
    at: int | None = DEFAULT_AT
    at_s: float | None = None
    repeat: bool = False

    @property
    def label(self) -> str:
        return f"{self.name}{self.code or ''}"


def parse_fault(spec: str) -> Fault:
    """Parse ``NAME[N][@N|@Ts][+]`` (see the module docstring)."""
    m = _SPEC.match(spec.strip().lower())
    if not m or m["name"] not in FAULT_NAMES:
        raise ConfigError(f"unknown fault {spec!r}; faults: {', '.join(FAULT_NAMES)} "
                          "(error needs a code: error5), optionally @N, @Ts and a trailing +")
    name = m["name"]
    code = int(m["code"]) if m["code"] else None
    if (name == "error") != (code is not None):
        raise ConfigError(f"fault {spec!r}: only 'error' takes a code (error1 … error9)")
    at: int | None = DEFAULT_AT
    at_s: float | None = None
    if m["at"] is not None:
        if m["s"]:
            at, at_s = None, float(m["at"])
        else:
            if "." in m["at"]:
                raise ConfigError(f"fault {spec!r}: a request number is an integer")
            at = int(m["at"])
            if at < 1:
                raise ConfigError(f"fault {spec!r}: requests count from 1")
    return Fault(name, code, at, at_s, bool(m["rep"]))


@dataclass
class FaultPlan:
    """Decides which faults hit each request. Call :meth:`on_request` once per request."""

    faults: list[Fault] = field(default_factory=list)
    supported: frozenset[str] | None = None
    delay_s: float = 0.5
    requests: int = 0
    t_first: float | None = None
    fired: list[str] = field(default_factory=list)
    _done: set[int] = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.supported is not None:
            for f in self.faults:
                if f.name not in self.supported:
                    raise ConfigError(f"fault {f.label!r} does not apply to this board "
                                      f"(it takes: {', '.join(sorted(self.supported))})")

    @classmethod
    def parse(cls, specs: list[str] | tuple[str, ...], supported: frozenset[str] | None = None,
              delay_s: float = 0.5) -> FaultPlan:
        return cls([parse_fault(s) for s in specs], supported=supported, delay_s=delay_s)

    def on_request(self, now: float) -> list[Fault]:
        """Count one request; the faults that fire on it."""
        self.requests += 1
        if self.t_first is None:
            self.t_first = now
        out = []
        for k, f in enumerate(self.faults):
            if k in self._done and not f.repeat:
                continue
            due = (self.requests >= f.at) if f.at is not None else (
                now - self.t_first >= (f.at_s or 0.0))
            if not due:
                continue
            self._done.add(k)
            out.append(f)
            if len(self.fired) < 1000:
                self.fired.append(f.label)
            log.info("fault %s fired at request %d", f.label, self.requests)
        return out


class PlantBoard:
    """A simulated module behind a current-mode output stage.

    :param preset: plant preset (``paper``, ``butterfly`` or a foreign family).
    :param module: module serial (seeds the ±10 % parameter spread), None for the nominal plant.
    :param defect: a deliberately broken module (:mod:`tecctl.plant.defects`), None: healthy.
    :param clock: the board's time; the plant is integrated up to ``clock.now()``.
    :param watchdog_s: turn the output off when the host sends nothing for this long while the
        output is on (0 disables it). Protects the laser when the host process dies.
    :param hw_limit_a: the output stage's own maximum current (A).
    :param leads: ``normal``, or ``reversed``: the module is wired the wrong way round (the board
        reports the current it drives; the module sees its negative).
    :param initial_tc: the module idles (no current, at rest) at this cold-side temperature
        (°C): the ambient is shifted so that it rests there, as a board in a warm or cold room
        does; None: the preset's ambient.
    """

    def __init__(self, preset: str = "paper", module: str | None = None, seed: int = 0,
                 clock: Clock | None = None, watchdog_s: float = 1.0, hw_limit_a: float = 4.0,
                 noise: bool = True, dt: float = 0.01, defect: str | None = None,
                 leads: str = "normal", initial_tc: float | None = None) -> None:
        if leads not in LEADS:
            raise ConfigError(f"leads must be one of {', '.join(LEADS)}, got {leads!r}")
        self.preset, self.module, self.defect, self.leads = preset, module, defect, leads
        self.clock: Clock = clock or MonotonicClock()
        self.sim = build_module(preset, module, dt=dt, noise_k=None if noise else 0.0, seed=seed,
                                t0=self.clock.now(), defect=defect)
        self.params = self.sim.params
        self.plant = self.sim.plant
        self.noise_k = self.sim.noise_k
        self.watchdog_s = watchdog_s
        self.hw_limit_a = hw_limit_a
        self.limit_a = hw_limit_a
        self.command_a = 0.0
        self.output_on = False
        self.sensor_fault: str | None = None
        self._frozen_c = math.nan
        self.watchdog_trips = 0
        self._last_host = self.sim.t_plant
        if initial_tc is not None:
            self.sim.set_ambient(self.sim.t_amb + initial_tc - self.sim.plant.measured_tc())
            self.sim.settle_at(initial_tc)  # at rest there (its holding current is now ~0)

    # -- plant -------------------------------------------------------------------------------
    def advance(self) -> None:
        """Integrate the plant up to the clock's present time (the module's fixed-step timeline,
        shared with the ``sim`` driver: :meth:`SimulatedModule.advance`)."""
        self.sim.advance(self.clock.now(), self.module_current())

    def applied_current(self) -> float:
        if not self.output_on:
            return 0.0
        lim = min(self.limit_a, self.hw_limit_a)
        return max(-lim, min(lim, self.command_a))

    def module_current(self) -> float:
        """The current through the module (A, + heats its cold side): the output's, or its
        negative with reversed leads."""
        return -self.applied_current() if self.leads == "reversed" else self.applied_current()

    def set_output(self, on: bool) -> None:
        self.advance()
        self.output_on = on

    def set_command(self, amps: float) -> None:
        self.advance()
        self.command_a = amps

    def set_limit(self, amps: float) -> None:
        self.advance()
        self.limit_a = amps

    def cold_side(self) -> float:
        """The measured cold-side temperature (°C), with sensor noise and any sensor fault."""
        self.advance()
        return self._sensor_reading()

    def cold_side_at(self, t: float) -> float:
        """:meth:`cold_side` with the plant integrated only up to ``t`` (≤ the clock's now): a
        board's own loop samples its sensor at its own instants between host requests."""
        self.sim.advance(t, self.module_current())
        return self._sensor_reading()

    def _sensor_reading(self) -> float:
        if self.sensor_fault == "nan":
            return float("nan")
        if self.sensor_fault == "range":
            return OUT_OF_RANGE_C
        if self.sensor_fault == "frozen":
            return self._frozen_c
        return self.sim.measure_tc()

    def sink(self) -> float:
        self.advance()
        return self.sim.sink()

    def voltage(self) -> float:
        """Terminal voltage: I R + Seebeck EMF across the module (seen from the board's
        terminals: reversed leads flip it)."""
        self.advance()
        v = self.sim.voltage(self.module_current())
        return -v if self.leads == "reversed" else v

    # -- host activity and the watchdog --------------------------------------------------------
    def host_seen(self) -> None:
        self._last_host = self.clock.now()

    def check_watchdog(self) -> bool:
        """Turn the output off if the host went quiet; True when it just tripped."""
        if self.watchdog_s <= 0 or not self.output_on:
            return False
        if self.clock.now() - self._last_host > self.watchdog_s:
            self.set_output(False)
            self.command_a = 0.0
            self.watchdog_trips += 1
            log.warning("watchdog: no command for %.2f s, output off", self.watchdog_s)
            return True
        return False

    def apply_fault(self, fault: Fault) -> None:
        if fault.name in LATCHED:
            if fault.name == "frozen" and self.sensor_fault != "frozen":
                self._frozen_c = self.cold_side()  # the last reading it took, from now on
            self.sensor_fault = fault.name
