"""The ``sim`` driver: the three-node plant behind the same interface as a real board.

It integrates the plant up to the clock's present time on every read, holding the last commanded
current (zero-order hold, as a board's DAC does). With a virtual clock it runs as fast as the CPU
allows; with the monotonic clock (``--realtime``) it follows wall time.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from tecctl.clock import Clock, MonotonicClock, VirtualClock
from tecctl.errors import ConfigError
from tecctl.plant.factory import make_plant
from tecctl.plant.params import PlantParams, module_seed
from tecctl_drivers.base import Driver, Limits, Sample


class SimDriver(Driver):
    """Simulated module.

    :param preset: plant preset name (``paper``, ``butterfly``, a foreign family of
        :mod:`tecctl.plant.foreign`) or explicit :class:`PlantParams`.
    :param module: module serial; seeds a reproducible ±10 % parameter spread (None: nominal).
    :param seed: seeds the sensor noise (combined with the module serial).
    :param realtime: follow wall time instead of running as fast as possible.
    :param dt: integration period (s); reads are quantised to it.
    """

    name: ClassVar[str] = "sim"
    description: ClassVar[str] = "simulated three-node TEC plant (default)"
    simulated: ClassVar[bool] = True

    def __init__(self, *, preset: str | PlantParams = "paper", module: str | None = None,
                 seed: int = 0, realtime: bool = False, dt: float = 0.01, spread: float = 0.10,
                 noise_k: float | None = None, limits: Limits | None = None, timeout: float = 1.0,
                 clock: Clock | None = None) -> None:
        if clock is None:
            clock = MonotonicClock() if realtime else VirtualClock()
        super().__init__(limits=limits, timeout=timeout, clock=clock)
        try:
            self.plant = make_plant(preset, module, spread, dt)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        #: the three-node parameters (None for a foreign family, which has none)
        self.params: PlantParams | None = getattr(self.plant, "params", None)
        self.preset = preset if isinstance(preset, str) else "custom"
        self.module = module
        self.noise_k = self.plant.noise_k if noise_k is None else noise_k
        self._rng = np.random.default_rng([seed, module_seed(module or "")])
        self._t_plant = self.clock.now()
        self._output = False
        self._command = 0.0
        #: additive current disturbance (A) on top of the command, for disturbance scenarios
        self.current_disturbance = 0.0

    def _open_device(self) -> None:
        self._t_plant = self.clock.now()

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
        now = self.clock.now()
        n = round((now - self._t_plant) / self.plant.dt)
        if n > 0:
            self.plant.step(self.applied_current(), n * self.plant.dt)
            self._t_plant += n * self.plant.dt

    def _read(self) -> Sample:
        self._advance()
        i = self.applied_current()
        truth = self.plant.truth(i)
        tc_meas = self.plant.measured_tc() + self.noise_k * float(self._rng.standard_normal())
        return Sample(t=self._t_plant, tc=tc_meas, current=i, extra={"t_sink": truth["th"]},
                      truth=truth)

    def start_run(self, initial_tc: float | None = None) -> None:
        """Start a run at rest at ``initial_tc``: the steady state that the holding current keeps
        there (so a fast package does not drift off its start before the first sample), or, where
        no current within the limit holds it, the hidden nodes at rest around a pinned cold side."""
        self._advance()
        if initial_tc is not None:
            try:
                self.settle_at(initial_tc)
                self._command = 0.0
            except (RuntimeError, ValueError):
                self.plant.reset(initial_tc)
        self._t_plant = self.clock.now()

    def settle_at(self, tc: float) -> float:
        """Put the module in the steady state that holds the cold side at ``tc`` °C and return
        the holding current (A). Simulator only: a board is pre-rolled by the loop instead."""
        self._advance()
        i_hold = self.plant.settle(tc)
        self._command = i_hold
        self._t_plant = self.clock.now()
        return i_hold

    def set_heat_load(self, watts: float) -> None:
        """Change the laser heat load (a bias-current step); a simulator-only disturbance."""
        self._advance()
        self.plant.q_laser = watts

    def set_ambient(self, t_amb: float) -> None:
        self._advance()
        self.plant.t_amb = t_amb

    def describe(self) -> dict[str, Any]:
        return {"driver": self.name, "preset": self.preset, "module": self.module,
                "plant": self.plant.describe(), "integration_dt": self.plant.dt,
                "noise_k": self.noise_k}
