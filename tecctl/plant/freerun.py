"""Free runs of the three-node model over logged currents, many runs and parameter sets at once
(what an output-error fit simulates)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tecctl.plant.dynamics import make_stepper
from tecctl.plant.params import PlantParams
from tecctl.plant.states import start_hidden, time_constants


def simulate_batch(p: PlantParams, tc0: np.ndarray, current: np.ndarray, dt: float,
                   substeps: int = 1, hidden0: tuple[Any, Any] | None = None) -> np.ndarray:
    """Free-run the model over ``current`` (n_steps, n_runs) from ``tc0`` (n_runs,).

    ``p`` may hold floats or arrays of shape (n_batch, 1) (a batch of parameter sets, e.g. the
    columns of a finite-difference Jacobian); the result is Tc at t_1..t_n of shape
    (n_steps, n_runs) or (n_steps, n_batch, n_runs). Hidden nodes start settled at ``tc0``
    (:func:`tecctl.plant.states.start_hidden`) unless ``hidden0`` gives them.
    """
    step = make_stepper(p, dt, substeps)
    shape = np.broadcast_shapes(np.shape(tc0), *(np.shape(v) for k, v in p.to_dict().items()
                                                  if k != "junction"))
    tc = np.broadcast_to(tc0, shape).astype(float)
    tm, th = start_hidden(p, tc) if hidden0 is None else hidden0
    tm = np.broadcast_to(tm, shape).astype(float)
    th = np.broadcast_to(th, shape).astype(float)
    out = np.empty((current.shape[0], *shape))
    q, ta = p.q_laser, p.t_amb
    for k in range(current.shape[0]):
        tc, tm, th = step(tc, tm, th, current[k], q, ta)
        out[k] = tc
    return out


def choose_substeps(p: PlantParams, dt: float) -> int:
    """RK4 substeps per sample so that h <= the fastest time constant (at least 1; checked
    against the 10 ms simulator: < 0.1 mK added error on both presets)."""
    tau = float(np.min(time_constants(p)))
    return max(1, math.ceil(dt / tau))
