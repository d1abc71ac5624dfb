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
from typing import Any, ClassVar, Protocol, runtime_checkable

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
    ``current_measured`` is False on a cycle that skipped the current readback
    (:meth:`Driver.set_current_readback_every`): ``current`` is then the commanded current.
    """

    t: float
    tc: float
    current: float
    extra: dict[str, float] = field(default_factory=dict)
    truth: dict[str, float] | None = None
    current_measured: bool = True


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
        #: read the actual current on every this-many-th :meth:`read` (1: every one)
        self.current_readback_every = 1
        #: whether the last :meth:`set_current` needed a retried request (applied late)
        self.command_retried = False
        self.command_landed_at = math.nan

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
            self.command_landed_at = self._command_landing_time()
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
        retries = self._retried_requests()
        self._set_current(self._sign * amps)
        self.command_retried = self._retried_requests() > retries
        #: when the command reached the module (the driver's clock): the moment the current
        #: changed, which a fit at sub-period precision needs (logged as ``t_cmd_s``)
        self.command_landed_at = self._command_landing_time()
        self._setpoint = amps
        return amps

    def _command_landing_time(self) -> float:
        """When the last :meth:`_set_current` reached the module: now, by default (the
        simulator, a link whose reply is negligible); a serial driver knows better (the end of
        its request on the wire, before the board's reply)."""
        return self.clock.now()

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
        if not s.current_measured:  # a skipped readback: what was commanded, tecctl's sign
            s = replace(s, current=self._setpoint)
        elif self._sign < 0:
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

    def start_run(self, initial_tc: float | None = None) -> bool:
        """Begin one run of a profile; True when the module now *is* at rest at ``initial_tc``.
        The simulator puts it there; a real board cannot, and starts from wherever the last run
        left it (False, recorded in the log: the identification then carries each run's hidden
        state over from the run before instead of assuming it settled)."""
        return False

    def cycle_cost_s(self) -> float:
        """Seconds the link needs for one cycle of a loop (one :meth:`read` and one
        :meth:`set_current`) before any host time: the bytes on the wire at the link's speed
        plus the board's response latency. 0 for a link that costs nothing (the simulator);
        a loop's period must leave room for it (:func:`tecctl.control.period.choose_period`)."""
        return 0.0

    def current_readback_cost_s(self) -> float:
        """The part of :meth:`cycle_cost_s` (s) that reading the actual current takes and that a
        cycle may skip (:meth:`set_current_readback_every`); 0 where the current comes with the
        temperature (a status frame, the simulator) and skipping saves nothing."""
        return 0.0

    def set_current_readback_every(self, every: int) -> None:
        """Read the actual current only on every ``every``-th :meth:`read` (the first included);
        the others report the commanded current, ``current_measured`` False. The Tc window and
        the runaway watch see every reading whatever ``every`` is: the watch runs on Tc and the
        commanded current; the over-limit current check sees a measured current every
        ``every`` readings. A driver whose readback costs nothing reads it every time."""
        if not (isinstance(every, int) and every >= 1):
            raise ValueError(f"current readback interval must be an integer >= 1, got {every!r}")
        self.current_readback_every = every

    def _retried_requests(self) -> int:
        """Requests the link has retried so far (a driver without retries: 0)."""
        return 0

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


# -- optional capability: the board's own temperature loop --------------------------------------
@dataclass(frozen=True)
class BoardLoopSettings:
    """What a board's own temperature controller runs on (``tecctl deploy`` writes it).

    ``kp_a_per_k`` (A/K), ``ti_s`` and ``td_s`` (s) are the ISA-form PID's gains in tecctl's units:
    Ki = Kp/Ti, Kd = Kp·Td (``ti_s`` = 0: no integral); ``target_c`` the setpoint (°C);
    ``current_limit_a`` / ``voltage_limit_v`` the output stage's limits (None: leave the board's);
    ``ramp_k_per_s`` the board's own setpoint ramp (K/s: its target moves toward ``target_c`` at
    this rate; None: leave the board's, or, read back, a board that has none).
    """

    target_c: float
    kp_a_per_k: float
    ti_s: float
    td_s: float
    current_limit_a: float
    voltage_limit_v: float | None = None
    ramp_k_per_s: float | None = None

    @classmethod
    def from_gains(cls, kp: float, ki: float, kd: float, *, target_c: float,
                   current_limit_a: float, voltage_limit_v: float | None = None,
                   ramp_k_per_s: float | None = None) -> BoardLoopSettings:
        """From tecctl's parallel gains (A/K, A/(K·s), A·s/K): Ti = Kp/Ki, Td = Kd/Kp."""
        if not (kp > 0 and math.isfinite(kp)) or ki < 0 or kd < 0:
            raise ValueError(f"a board PID needs Kp > 0 and Ki, Kd >= 0 (got Kp={kp:g}, "
                             f"Ki={ki:g}, Kd={kd:g}): the ISA form has no pure I or D term")
        return cls(target_c=target_c, kp_a_per_k=kp, ti_s=kp / ki if ki > 0 else 0.0,
                   td_s=kd / kp, current_limit_a=current_limit_a, voltage_limit_v=voltage_limit_v,
                   ramp_k_per_s=ramp_k_per_s)


@runtime_checkable
class OnBoardLoop(Protocol):
    """A driver whose board runs its own temperature controller and can be handed the gains
    (``tecctl deploy``). Optional: :func:`on_board_loop` tells a driver that lacks it.

    While the board's loop runs the host only reads (:meth:`Driver.read`: the Tc window still
    trips, and a trip or any way out of the driver's context turns the board's output off);
    :meth:`release_running` is the one way to leave it running, on purpose.
    """

    def read_board_loop(self) -> BoardLoopSettings:
        """What the board holds now (its voltage limit included)."""
        ...

    def write_board_loop(self, settings: BoardLoopSettings) -> dict[str, float]:
        """Write ``settings`` into the board's RAM; returns what was written, by parameter."""
        ...

    def set_board_target(self, target_c: float) -> None: ...

    def start_board_loop(self) -> None:
        """Select the board's own temperature controller as the output's input, output on."""
        ...

    def stop_board_loop(self) -> None:
        """Output off; the board keeps its own controller selected (what a flash then saves)."""
        ...

    def save_board_to_flash(self) -> None:
        """Store the board's present configuration in its flash (wears it: on request only)."""
        ...

    def release_running(self) -> None:
        """Close the link leaving the board's own loop running (refused unless it runs)."""
        ...


def on_board_loop(driver: Any) -> OnBoardLoop:
    """``driver`` (an instance or class) as an :class:`OnBoardLoop`, or a DriverNotAvailable
    naming the drivers that have one."""
    ok = (issubclass(driver, OnBoardLoop) if isinstance(driver, type)
          else isinstance(driver, OnBoardLoop))
    if not ok:
        name = getattr(driver, "name", type(driver).__name__)
        raise DriverNotAvailable(f"driver {name!r} cannot run a loop on its board: deploy needs "
                                 "a board with its own temperature controller (--driver mecom)")
    return driver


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
