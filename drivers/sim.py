"""The ``sim`` driver: a simulated module (any plant family) behind the same interface as a real board.

It integrates the plant up to the clock's present time on every read, holding the last commanded
current (zero-order hold, as a board's DAC does). With a virtual clock it runs as fast as the CPU
allows; with the monotonic clock (``--realtime``) it follows wall time. The module itself — plant,
fixed-step timeline, sensor noise — is :class:`tecctl.plant.module.SimulatedModule`, shared with
the emulated boards.
"""

from __future__ import annotations

from typing import Any, ClassVar

from tecctl.clock import Clock, MonotonicClock, VirtualClock
from tecctl.driver import Driver, Limits, Sample
from tecctl.plant.module import build_module
from tecctl.plant.params import PlantParams


class SimDriver(Driver):
    """Simulated module.

    :param preset: plant preset name (``paper``, ``butterfly``, a foreign family of
        :mod:`tecctl.plant.foreign`) or explicit :class:`PlantParams`.
    :param module: module serial; seeds a reproducible ±10 % parameter spread (None: nominal).
    :param seed: seeds the sensor noise (combined with the module serial).
    :param realtime: follow wall time instead of running as fast as possible.
    :param dt: integration period (s); reads are quantised to it.
    :param defect: a deliberately broken module (:mod:`tecctl.plant.defects`: weak-sink,
        sensor-offset, high-r, weak-bond); None: healthy.
    :param aging: how the module ages (:mod:`tecctl.plant.aging`: a profile name such as
        ``combined``, or an ``Aging``); None: it does not.
    :param hours: its operating hours at the start (the plant is aged to them).
    """

    name: ClassVar[str] = "sim"
    description: ClassVar[str] = "simulated TEC module: three-node presets or foreign families (default)"
    simulated: ClassVar[bool] = True

    def __init__(self, *, preset: str | PlantParams = "paper", module: str | None = None,
                 seed: int = 0, realtime: bool = False, dt: float = 0.01, spread: float = 0.10,
                 noise_k: float | None = None, limits: Limits | None = None, timeout: float = 1.0,
                 clock: Clock | None = None, polarity: str = "normal",
                 defect: str | None = None, aging: Any = None, hours: float = 0.0) -> None:
        if clock is None:
            clock = MonotonicClock() if realtime else VirtualClock()
        super().__init__(limits=limits, timeout=timeout, clock=clock, polarity=polarity)
        self.sim = build_module(preset, module, spread=spread, dt=dt, noise_k=noise_k, seed=seed,
                                t0=self.clock.now(), defect=defect, aging=aging, hours=hours)
        self.defect = defect
        self.params = self.sim.params
        self.plant = self.sim.plant
        self.noise_k = self.sim.noise_k
        self.preset = preset if isinstance(preset, str) else "custom"
        self.module = module
        self._output = False
        self._command = 0.0
        #: additive current disturbance (A) on top of the command, for disturbance scenarios
        self.current_disturbance = 0.0

    def _open_device(self) -> None:
        self.sim.resync(self.clock.now())

    def _close_device(self) -> None:
        pass

    def _set_output(self, on: bool) -> None:
        self._advance()
        self._output = on

    def _set_current(self, amps: float) -> None:
        self._advance()
        self._command = amps

    def applied_current(self) -> float:
        """The current flowing through the TEC: zero while the output stage is off."""
        return (self._command + self.current_disturbance) if self._output else 0.0

    def _advance(self) -> None:
        self.sim.advance(self.clock.now(), self.applied_current())

    def _read(self) -> Sample:
        self._advance()
        i = self.applied_current()
        tc_meas = self.sim.measure_tc()
        truth = self.sim.truth(i)
        # the sink sensor and the voltage readback a board reports (both without noise)
        extra = {"t_sink": truth["th"], "voltage": self.sim.voltage(i)}
        return Sample(t=self.sim.t_plant, tc=tc_meas, current=i, extra=extra, truth=truth)

    def start_run(self, initial_tc: float | None = None) -> bool:
        """Start a run at rest at ``initial_tc``: the steady state that the holding current keeps
        there (so a fast package does not drift off its start before the first sample), or, where
        no current within the limit holds it, the hidden nodes at rest around a pinned cold side."""
        self._advance()
        if initial_tc is not None:
            try:
                self.sim.settle_at(initial_tc)
                self._command = 0.0
            except ValueError:  # no current within the bracket holds it
                self.sim.reset(initial_tc)
            self.restart_watch()  # the module jumped to its new start on purpose
        self.sim.resync(self.clock.now())
        return initial_tc is not None

    def settle_at(self, tc: float) -> float:
        """Put the module in the steady state that holds the cold side at ``tc`` °C and return
        the holding current (A). Simulator only: a board is pre-rolled by the loop instead."""
        self._advance()
        i_hold = self.sim.settle_at(tc)
        self._command = i_hold
        self.sim.resync(self.clock.now())
        self.restart_watch()
        return self._sign * i_hold  # in tecctl's sign, as the driver's edge speaks

    def set_heat_load(self, watts: float) -> None:
        """Change the laser heat load (a bias-current step); a simulator-only disturbance."""
        self._advance()
        self.sim.set_heat_load(watts)

    def set_ambient(self, t_amb: float) -> None:
        self._advance()
        self.sim.set_ambient(t_amb)

    @property
    def operating_hours(self) -> float:
        """The module's operating hours (its age, :mod:`tecctl.plant.aging`)."""
        return self.sim.hours

    def fast_forward(self, hours: float) -> None:
        """Jump the module's age to ``hours`` operating hours (simulator only; between runs)."""
        self._advance()
        self.sim.fast_forward(hours)
        self.params = self.sim.params

    def set_operating_hours(self, hours: float) -> None:
        """Age the module to ``hours`` during a run, keeping its state (a long hold's drift)."""
        self._advance()
        self.sim.set_operating_hours(hours)
        self.params = self.sim.params

    def describe(self) -> dict[str, Any]:
        aging = self.sim.aging
        return {"driver": self.name, "preset": self.preset, "module": self.module,
                "defect": self.defect, "plant": self.sim.describe(), "integration_dt": self.plant.dt,
                "noise_k": self.noise_k,
                **({"aging": aging.to_dict(), "operating_hours": self.sim.hours}
                   if aging is not None else {})}
