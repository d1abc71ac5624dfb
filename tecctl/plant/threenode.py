"""The three-node TEC plant (paper section 3.1.2) as simulated modules: one module stepped at a
fixed period (:class:`ThreeNodePlant`) and many at once (:class:`PlantBatch`).

The equations and integrators are in :mod:`tecctl.plant.dynamics`, the equilibria in
:mod:`tecctl.plant.states`; both are re-exported here, where most callers import them from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from tecctl.plant.dynamics import Rhs, make_batch_stepper, make_rhs, make_rk4, make_stepper
from tecctl.plant.params import PlantParams
from tecctl.plant.states import (
    HOLD_BRACKET_A,
    holding_current,
    rest_hidden,
    settled_state,
    start_hidden,
    steady_state,
    time_constants,
)

__all__ = ["HOLD_BRACKET_A", "PlantBatch", "PlantState", "Rhs", "ThreeNodePlant",
           "holding_current", "make_batch_stepper", "make_rhs", "make_rk4", "make_stepper",
           "rest_hidden", "settled_state", "start_hidden", "steady_state", "time_constants"]


@dataclass
class PlantState:
    """True node temperatures (°C) of one simulated module."""

    tc: float
    tm: float
    th: float


class ThreeNodePlant:
    """One module stepped at a fixed period, the physics behind the ``sim`` driver and emulators.

    ``dt`` is the integration period (10 ms by default, the control period); ``step(current, dt)``
    may be called with any multiple of it.
    """

    def __init__(self, params: PlantParams, dt: float = 0.01, substeps: int = 1,
                 state: PlantState | None = None) -> None:
        self.params = params
        self.dt = dt
        self._step = make_stepper(params, dt, substeps)
        self._rhs = make_rhs(params)
        self.q_laser = params.q_laser
        self.t_amb = params.t_amb
        if state is None:
            tc, tm, th = steady_state(params, 0.0)
            state = PlantState(tc, tm, th)
        self.state = state
        self.time = 0.0

    def reset(self, tc: float, current: float = 0.0) -> None:
        """Put the module at rest with its cold side at ``tc`` °C: the hidden nodes take the values
        they would have in a steady state with that cold side pinned (heated or cooled by
        ``current`` through a fictitious load so that it is consistent): :func:`rest_hidden`."""
        tm, th = rest_hidden(self.params, tc, current, self.q_laser, self.t_amb)
        self.state = PlantState(tc, float(tm), float(th))
        self.time = 0.0

    def derivative(self, current: float) -> float:
        """True dT_c/dt (K/s) at the present state."""
        s = self.state
        return float(self._rhs(s.tc, s.tm, s.th, current, self.q_laser, self.t_amb)[0])

    def step(self, current: float, duration: float | None = None) -> PlantState:
        n = 1 if duration is None else max(1, round(duration / self.dt))
        s = self.state
        tc, tm, th = s.tc, s.tm, s.th
        step, q, ta = self._step, self.q_laser, self.t_amb
        for _ in range(n):
            tc, tm, th = step(tc, tm, th, current, q, ta)
        self.state = PlantState(tc, tm, th)
        self.time += n * self.dt
        return self.state


class PlantBatch:
    """Many modules at once: every state and parameter is an array of shape (n_modules,).

    The state lives in one array of shape (3, n_modules) (rows T_c, T_m, T_h, °C); ``tc``, ``tm``
    and ``th`` are views of it, replaced (never written in place) by every step.
    """

    def __init__(self, params: list[PlantParams], dt: float = 0.01, substeps: int = 1) -> None:
        if not params:
            raise ValueError("PlantBatch needs at least one module")
        junctions = {p.junction for p in params}
        if len(junctions) != 1:
            raise ValueError("all modules of a batch must share the junction topology")
        stacked = {k: np.array([getattr(p, k) for p in params], dtype=float)
                   for k in params[0].to_dict() if k != "junction"}
        self.params = PlantParams(**stacked, junction=params[0].junction)  # type: ignore[arg-type]
        self.n = len(params)
        self.dt = dt
        self._step = make_batch_stepper(self.params, dt, substeps)
        self.q_laser = np.asarray(self.params.q_laser, dtype=float)
        self.t_amb = np.asarray(self.params.t_amb, dtype=float)
        self.x = np.array([steady_state(p, 0.0) for p in params], dtype=float).T.copy()

    def _set_row(self, k: int, value: Any) -> None:
        x = self.x.copy()
        x[k] = value
        self.x = x

    @property
    def tc(self) -> np.ndarray:
        return self.x[0]

    @tc.setter
    def tc(self, value: Any) -> None:
        self._set_row(0, value)

    @property
    def tm(self) -> np.ndarray:
        return self.x[1]

    @tm.setter
    def tm(self, value: Any) -> None:
        self._set_row(1, value)

    @property
    def th(self) -> np.ndarray:
        return self.x[2]

    @th.setter
    def th(self, value: Any) -> None:
        self._set_row(2, value)

    def step(self, current: np.ndarray | float, n: int = 1) -> np.ndarray:
        """Advance ``n`` periods under ``current`` (A, shape (n_modules,) or scalar); returns T_c."""
        x, step, q, ta = self.x, self._step, self.q_laser, self.t_amb
        for _ in range(n):
            x = step(x, current, q, ta)
        self.x = x
        return x[0]
