"""One simulated module as a board sees it: the three-node plant advanced in fixed steps under a
held current, with sensor noise, a heat load and an ambient that can change.

The ``sim`` driver and every emulated board (MeCom, ASCII, CAN) run this one implementation, so
they cannot drift apart: the same preset, serial, seed and command sequence give the same
trajectory and the same noise through either. :func:`build_module` is the one place a simulated
module is constructed from a preset name and serial.
"""

from __future__ import annotations

import numpy as np

from tecctl.errors import ConfigError
from tecctl.plant.params import PlantParams, module_params, module_seed
from tecctl.plant.states import settled_state
from tecctl.plant.threenode import PlantState, ThreeNodePlant


class SimulatedModule:
    """A module plant on a host-independent timeline.

    :param params: the module's plant.
    :param dt: the integration period (s); the plant only ever moves by whole periods.
    :param noise_k: standard deviation of the cold-side sensor noise (K).
    :param seed: seeds the sensor noise, combined with the module ``serial`` so that two modules of
        one run draw different noise.
    :param t0: the timeline's start (s, on the caller's clock).
    """

    def __init__(self, params: PlantParams, *, dt: float = 0.01, noise_k: float | None = None,
                 seed: int = 0, serial: str | None = None, t0: float = 0.0) -> None:
        self.params = params
        self.plant = ThreeNodePlant(params, dt=dt)
        self.noise_k = params.noise_k if noise_k is None else noise_k
        self._rng = np.random.default_rng([seed, module_seed(serial or "")])
        self.t_plant = t0

    @property
    def dt(self) -> float:
        return self.plant.dt

    @property
    def state(self) -> PlantState:
        return self.plant.state

    @property
    def q_laser(self) -> float:
        """The laser heat load on the cold node (W)."""
        return float(self.plant.q_laser)

    @property
    def t_amb(self) -> float:
        return float(self.plant.t_amb)

    def advance(self, now: float, current: float) -> None:
        """Integrate up to ``now`` under ``current`` (A) held since the last call. The plant moves
        by the *nearest* whole number of periods: with a float period (0.1 s is not a multiple of
        0.01 s in binary) truncation would lose a period now and then; the remainder (under half
        a period either way) is carried, so the timeline never drifts from the clock."""
        n = round((now - self.t_plant) / self.plant.dt)
        if n > 0:
            self.plant.step(current, n * self.plant.dt)
            self.t_plant += n * self.plant.dt

    def resync(self, now: float) -> None:
        """Start the timeline afresh at ``now`` (the time in between is not simulated)."""
        self.t_plant = now

    def measure_tc(self) -> float:
        """The cold-side reading (°C): the true T_c plus one draw of sensor noise."""
        return self.plant.state.tc + self.noise_k * float(self._rng.standard_normal())

    def derivative(self, current: float) -> float:
        """True dT_c/dt (K/s) at the present state under ``current``."""
        return self.plant.derivative(current)

    def voltage(self, current: float) -> float:
        """Terminal voltage (V) under ``current``: I R + the Seebeck EMF across the module."""
        s, p = self.plant.state, self.params
        tj = s.tc if p.junction == "c" else s.tm
        return float(current * p.resistance(s.th) + p.alpha(s.th) * (s.th - tj))

    def set_heat_load(self, watts: float) -> None:
        self.plant.q_laser = watts

    def set_ambient(self, t_amb: float) -> None:
        self.plant.t_amb = t_amb

    def settle_at(self, tc: float) -> float:
        """Put the module in the steady state that holds the cold side at ``tc`` °C (under the
        present heat load and ambient); returns the holding current (A). ``ValueError`` where no
        current within :data:`~tecctl.plant.states.HOLD_BRACKET_A` holds it."""
        s = settled_state(self.params, tc, self.q_laser, self.t_amb)
        if not bool(s.ok):
            raise ValueError(f"no current within the holding bracket keeps the cold side at {tc} °C")
        self.plant.state = PlantState(float(tc), float(s.tm), float(s.th))
        return float(s.current)


def build_module(preset: str | PlantParams, serial: str | None, *, spread: float = 0.10,
                 dt: float = 0.01, noise_k: float | None = None, seed: int = 0,
                 t0: float = 0.0) -> SimulatedModule:
    """The simulated module ``serial`` of ``preset`` (a name or explicit parameters; serial None:
    the nominal plant) — the one plant construction behind the ``sim`` driver and the emulated
    boards. An unknown preset is a :class:`~tecctl.errors.ConfigError`."""
    try:
        params = module_params(preset, serial, spread)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return SimulatedModule(params, dt=dt, noise_k=noise_k, seed=seed, serial=serial, t0=t0)
