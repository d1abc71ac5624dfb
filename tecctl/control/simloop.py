"""A minimal closed loop for tuning: one controller against one simulated three-node module.

Timing of one period k (t_k = k*dt): read the cold side (true T_c + seeded Gaussian noise), ask
the controller for the current, hold that current over [t_k, t_k + dt] (zero-order hold, as a
board's DAC does). The loop starts at rest: the plant in the steady state that holds the first
setpoint, and, with ``bumpless=True``, the controller's integrator at that holding current (a
loop that has been regulating for a long time), so a step scenario shows the step response and
not a start-up transient. The full scenario engine (disturbances, logs, many controllers) is built
on top of this elsewhere.

:func:`step_metrics` scores a single setpoint step (the paper's Table 4 "Step" row).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from tecctl.plant.params import PlantParams
from tecctl.plant.threenode import PlantState, ThreeNodePlant, holding_current, steady_state


class Controller(Protocol):
    def update(self, setpoint: float, measurement: float, dt: float) -> float: ...

    def reset(self, u0: float = 0.0) -> None: ...


#: a setpoint schedule: a constant, or (time s, setpoint °C) pairs, each held from its time on
Schedule = float | Sequence[tuple[float, float]]


def setpoint_array(schedule: Schedule, t: np.ndarray) -> np.ndarray:
    """The piecewise-constant setpoint at times ``t``; before the first pair, its value."""
    if isinstance(schedule, int | float):
        return np.full(len(t), float(schedule))
    pairs = sorted((float(a), float(b)) for a, b in schedule)
    if not pairs:
        raise ValueError("empty setpoint schedule")
    times = np.array([a for a, _ in pairs])
    values = np.array([b for _, b in pairs])
    idx = np.searchsorted(times, t + 1e-9, side="right") - 1
    return np.asarray(values[np.maximum(idx, 0)])


@dataclass
class LoopResult:
    t: np.ndarray  # s
    setpoint: np.ndarray  # °C
    tc_meas: np.ndarray  # °C, what the controller saw
    tc_true: np.ndarray  # °C, the plant's cold node at the same instant
    current: np.ndarray  # A, applied over [t, t + dt]


def run_loop(controller: Controller, params: PlantParams, schedule: Schedule, duration: float,
             dt: float = 0.01, noise_k: float = 0.002, seed: int = 0, bumpless: bool = True,
             limit_a: float = 1.5, initial_tc: float | None = None) -> LoopResult:
    """Run ``controller`` against the three-node plant ``params`` for ``duration`` s at period
    ``dt`` (100 Hz by default) with ``noise_k`` K of Gaussian sensor noise (seeded by ``seed``).

    The plant starts in the steady state holding ``initial_tc`` (default: the first setpoint, so a
    step at t = 0 is ``schedule=27.0, initial_tc=25.0``); ``bumpless`` resets the
    controller's integrator to that holding current (otherwise to 0). Commands beyond
    ±``limit_a`` are clamped, as the driver would.
    """
    n = round(duration / dt)
    t = np.arange(n) * dt
    sp = setpoint_array(schedule, t)
    i0 = holding_current(params, float(sp[0]) if initial_tc is None else initial_tc)
    plant = ThreeNodePlant(params, dt=dt, state=PlantState(*steady_state(params, i0)))
    controller.reset(i0 if bumpless else 0.0)
    noise = noise_k * np.random.default_rng(seed).standard_normal(n)
    meas = np.empty(n)
    true = np.empty(n)
    cur = np.empty(n)
    step, q, ta = plant._step, plant.q_laser, plant.t_amb
    s = plant.state
    tc, tm, th = s.tc, s.tm, s.th
    for k in range(n):
        y = tc + float(noise[k])
        u = controller.update(float(sp[k]), y, dt)
        u = min(max(u, -limit_a), limit_a)
        true[k], meas[k], cur[k] = tc, y, u
        tc, tm, th = step(tc, tm, th, u, q, ta)
    plant.state = PlantState(tc, tm, th)
    return LoopResult(t, sp, meas, true, cur)


def step_metrics(t: np.ndarray, y: np.ndarray, setpoint: float, start: float, t_step: float,
                 band_k: float, ss_window_s: float = 10.0) -> dict[str, Any]:
    """Figures of one setpoint step from ``start`` to ``setpoint`` at ``t_step``.

    - ``settling_s``: time after the step until |y - setpoint| stays within ``band_k`` to the end
      of the record (``inf`` if it never does, 0 if it always is);
    - ``overshoot_k``: largest excursion beyond the setpoint in the step's direction (>= 0);
    - ``ss_error_k``: mean |y - setpoint| over the last ``ss_window_s`` s of the record.
    """
    after = t >= t_step - 1e-9
    ta, ya = t[after], y[after]
    err = ya - setpoint
    outside = np.flatnonzero(np.abs(err) > band_k)
    if len(outside) == 0:
        settling = 0.0
    elif outside[-1] == len(err) - 1:
        settling = float("inf")
    else:
        settling = float(ta[outside[-1] + 1] - t_step)
    direction = 1.0 if setpoint >= start else -1.0
    overshoot = max(0.0, float(np.max(direction * err)))
    window = t >= t[-1] - ss_window_s + 1e-9
    ss = float(np.mean(np.abs(y[window] - setpoint)))
    return {"settling_s": settling, "overshoot_k": overshoot, "ss_error_k": ss}
