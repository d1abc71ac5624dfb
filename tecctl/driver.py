"""The driver contract — :class:`Driver`, :class:`Sample`, :class:`Limits` — and the driver registry.

Both live in tecctl so that the library depends on the contract only, never on a driver: the
built-in drivers (the ``tecctl_drivers`` package) and third-party ones implement it, and the
registry names them as ``"module:Class"`` strings imported only when asked for (so
``tecctl --help`` never imports pyserial or python-can; python-can's ``can.interfaces`` shape).
Third parties add drivers through the entry-point group ``tecctl.drivers``::

    [project.entry-points."tecctl.drivers"]
    myboard = "my_package.board:MyBoardDriver"

Public methods of :class:`Driver` validate, enforce the safety limits and keep the bookkeeping;
each driver overrides only the ``_private`` hooks (the python-can ``BusABC`` shape). A driver is a
context manager, and every way out of it — normal exit, exception, Ctrl-C, limit trip — disables
the output.

Current sign convention: a positive current heats the cold side (see :mod:`tecctl.plant.params`).
"""

from __future__ import annotations

import importlib
import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from importlib.metadata import entry_points
from types import TracebackType
from typing import Any, ClassVar

from tecctl.clock import Clock, MonotonicClock
from tecctl.errors import DriverError, DriverNotAvailable, LimitTrip
from tecctl.safety import RunawayGuard, RunawayLimits

log = logging.getLogger(__name__)

#: the upper edge of the default Tc window (°C): a DFB laser is rated to about 75 °C case
#: temperature (``--tc-max`` overrides it)
DEFAULT_TC_MAX_C = 75.0
DEFAULT_TC_MIN_C = -5.0
#: ``--polarity``: how the module's leads are wired. ``reversed``: a positive board current
#: cools the cold side, so the driver flips the sign of every command and every current
#: readback at its edge (controllers, logs and limits keep tecctl's convention: + heats)
POLARITIES = ("normal", "reversed")


@dataclass(frozen=True)
class Limits:
    """Safety limits a driver enforces on every command and every reading.

    ``current_a`` clamps every command (and is written to boards that have a hardware limit);
    a cold-side reading outside ``[tc_min_c, tc_max_c]`` trips the run. The Tc window protects the
    laser: a DFB is rated to roughly 0-75 °C case temperature, so the default upper edge is
    75 °C. Beside the window every driver runs the runaway watch (:mod:`tecctl.safety`).
    """

    current_a: float = 1.5
    tc_min_c: float = DEFAULT_TC_MIN_C
    tc_max_c: float = DEFAULT_TC_MAX_C

    def __post_init__(self) -> None:
        if not (self.current_a > 0 and math.isfinite(self.current_a)):
            raise ValueError(f"current limit must be a positive number of amperes, got {self.current_a}")
        if not self.tc_min_c < self.tc_max_c:
            raise ValueError("Tc window must have tc_min_c < tc_max_c")


@dataclass
class Sample:
    """One reading of the board.

    ``t`` is the driver clock's time (s); ``tc`` the cold-side (object) temperature (°C);
    ``current`` the actual output current the board reports (A); ``extra`` whatever else the board
    reports (sink temperature, voltage, status bits); ``truth`` only on the simulator: the true node
    temperatures and heat load, for scoring — never an input to a fit or a controller.
    """

    t: float
    tc: float
    current: float
    extra: dict[str, float] = field(default_factory=dict)
    truth: dict[str, float] | None = None


class Driver(ABC):
    """A TEC driver board (or the simulated plant) driven in current mode from the host.

    :param limits: the safety limits enforced on every command and reading.
    :param timeout: seconds every read may take before :class:`DriverTimeout`.
    :param clock: the clock the caller's loop runs on; real boards use the monotonic clock, the
        simulator a virtual one unless asked to run in real time.
    :param polarity: ``normal`` or ``reversed`` (:data:`POLARITIES`): with reversed leads every
        command and current readback is sign-flipped here, at the driver's edge.

    Every reading also feeds the runaway watch (:mod:`tecctl.safety`); a loop that regulates to a
    setpoint declares it with :meth:`set_target` so the watch can tell a stalled module.
    """

    #: name in the registry (``--driver NAME``)
    name: ClassVar[str] = "abstract"
    #: one line for ``tecctl drivers``
    description: ClassVar[str] = ""
    #: whether the driver reports simulator truth in its samples
    simulated: ClassVar[bool] = False

    def __init__(self, *, limits: Limits | None = None, timeout: float = 1.0,
                 clock: Clock | None = None, polarity: str = "normal") -> None:
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        if polarity not in POLARITIES:
            raise ValueError(f"polarity must be one of {', '.join(POLARITIES)}, got {polarity!r}")
        self.limits = limits or Limits()
        self.polarity = polarity
        self._sign = -1.0 if polarity == "reversed" else 1.0
        self.runaway = RunawayGuard(self.limits.current_a, RunawayLimits())
        self._target: float | None = None
        self.timeout = timeout
        self.clock: Clock = clock or MonotonicClock()
        self._open = False
        self._enabled = False
        self._setpoint = 0.0
        self.clamped_commands = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> Driver:
        if not self._open:
            self._open_device()
            self._open = True
            try:
                self._apply_current_limit(self.limits.current_a)
            except BaseException:
                self.close()
                raise
        return self

    def close(self) -> None:
        """Disable the output (always attempted, even after a fault), then release the device."""
        if not self._open:
            return
        try:
            self.disable_output()
        except DriverError as exc:  # the link may be gone; still release it
            log.warning("could not disable the output on close: %s", exc)
        finally:
            self._open = False
            self._close_device()

    def __enter__(self) -> Driver:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def output_enabled(self) -> bool:
        """What the host last commanded; drivers of boards read it back where they can."""
        return self._enabled

    # -- commands ----------------------------------------------------------------------------
    def enable_output(self) -> None:
        self._require_open()
        self.runaway.reset()
        self._set_output(True)
        self._enabled = True

    def disable_output(self) -> None:
        self._setpoint = 0.0
        self._target = None
        self.runaway.reset()
        try:
            self._set_current(0.0)
        finally:
            try:
                self._set_output(False)
            finally:
                # over a dead link the off command may not arrive (the board's watchdog is then
                # what turns it off, and the link error propagates), but the host never again
                # treats the output as on: nothing is commanded through a closed driver
                self._enabled = False

    def set_current(self, amps: float) -> float:
        """Command the TEC current (A), clamped to the limit; returns what was commanded."""
        self._require_open()
        if not math.isfinite(amps):
            raise ValueError(f"current command must be finite, got {amps}")
        lim = self.limits.current_a
        if abs(amps) > lim:
            self.clamped_commands += 1
            amps = math.copysign(lim, amps)
        self._set_current(self._sign * amps)
        self._setpoint = amps
        return amps

    @property
    def setpoint(self) -> float:
        """The last commanded current (A, tecctl's sign convention)."""
        return self._setpoint

    def set_target(self, tc: float | None) -> None:
        """Declare the temperature (°C) the running loop regulates to (None: it has none, as a
        sweep): the runaway watch then also stops a module that does not respond to a current
        saturated toward it."""
        self._target = tc

    def restart_watch(self) -> None:
        """Forget the runaway watch's history: for a driver whose module state jumps on purpose
        (the simulator's new run), never to silence a trip."""
        self.runaway.reset()

    def read(self) -> Sample:
        """Read one sample; trips (output off, :class:`LimitTrip`) outside the Tc window, on a
        current beyond the limit, a reading that is not a number, or a runaway
        (:mod:`tecctl.safety`). The current is in tecctl's sign convention whatever the wiring."""
        self._require_open()
        s = self._read()
        if self._sign < 0:
            s = replace(s, current=-s.current)
        reason = None
        if not (math.isfinite(s.tc) and math.isfinite(s.current)):
            reason = f"board reports a non-numeric reading (Tc={s.tc}, I={s.current})"
        elif not (self.limits.tc_min_c <= s.tc <= self.limits.tc_max_c):
            reason = (f"cold side {s.tc:.3f} °C outside the window "
                      f"[{self.limits.tc_min_c:g}, {self.limits.tc_max_c:g}] °C")
        elif abs(s.current) > 1.1 * self.limits.current_a + 0.01:
            reason = f"board reports {s.current:.3f} A beyond the {self.limits.current_a:g} A limit"
        elif self._enabled:
            reason = self.runaway.observe(s.t, s.tc, self._setpoint, self._target)
        if reason is not None:
            try:
                self.disable_output()
            except DriverError as exc:  # the trip is what the user must hear about
                log.warning("could not disable the output after a trip: %s", exc)
            raise LimitTrip(reason)
        return s

    def start_run(self, initial_tc: float | None = None) -> None:
        """Begin one run of a profile. The simulator puts the module at rest at ``initial_tc``;
        a real board cannot, and starts from wherever it is."""
        return None

    def describe(self) -> dict[str, Any]:
        """Self-description written into every log (board id, firmware, port, …)."""
        return {"driver": self.name}

    def _require_open(self) -> None:
        if not self._open:
            raise DriverError(f"driver {self.name!r} is not open")

    # -- what each driver implements -----------------------------------------------------------
    @abstractmethod
    def _open_device(self) -> None: ...

    @abstractmethod
    def _close_device(self) -> None: ...

    @abstractmethod
    def _set_output(self, on: bool) -> None: ...

    @abstractmethod
    def _set_current(self, amps: float) -> None: ...

    @abstractmethod
    def _read(self) -> Sample: ...

    def _apply_current_limit(self, amps: float) -> None:
        """Write the limit into the board's own hardware limit, where it has one."""
        return None


# -- registry ------------------------------------------------------------------------------
ENTRY_POINT_GROUP = "tecctl.drivers"

BUILTIN_DRIVERS: dict[str, tuple[str, str]] = {
    "sim": ("tecctl_drivers.sim:SimDriver", "simulated TEC module: three-node presets or foreign families (default)"),
    "mecom": ("tecctl_drivers.mecom:MeComDriver", "Meerstetter TEC boards over MeCom serial/TCP"),
    "ascii": ("tecctl_drivers.ascii:AsciiDriver", "Arroyo-style SCPI TEC sources (line-based serial)"),
    "can": ("tecctl_drivers.can_driver:CanDriver", "tecctl CAN TEC profile over python-can"),
}


def available_drivers() -> dict[str, tuple[str, str]]:
    """Every known driver: name -> (target, description). Built-ins first, then entry points
    (an entry point may not shadow a built-in)."""
    out = dict(BUILTIN_DRIVERS)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in out:
            out[ep.name] = (ep.value, f"third-party driver from {ep.value.split(':')[0]}")
    return out


def get_driver_class(name: str) -> type[Any]:
    drivers = available_drivers()
    if name not in drivers:
        raise DriverNotAvailable(f"unknown driver {name!r}; available: {', '.join(sorted(drivers))}")
    target = drivers[name][0]
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DriverNotAvailable(f"driver {name!r} cannot be loaded: {exc}") from exc
    try:
        cls: type[Any] = getattr(module, cls_name)
        return cls
    except AttributeError:
        raise DriverNotAvailable(f"driver {name!r}: {module_name} has no {cls_name}") from None


def open_driver(name: str, **options: Any) -> Any:
    """Instantiate (not yet open) the driver ``name`` with its options."""
    cls = get_driver_class(name)
    try:
        return cls(**options)
    except TypeError as exc:
        raise DriverNotAvailable(f"driver {name!r} does not take these options: {exc}") from exc
