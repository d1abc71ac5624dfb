"""Free runs of the three-node model over logged currents, many runs and parameter sets at once
(what an output-error fit simulates)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tecctl.plant.dynamics import make_batch_stepper
from tecctl.plant.params import PlantParams
from tecctl.plant.states import start_hidden, time_constants


def simulate_batch(p: PlantParams, tc0: np.ndarray, current: np.ndarray, dt: float,
                   substeps: int = 1, hidden0: tuple[Any, Any] | None = None,
                   lag_s: Any = None) -> np.ndarray:
    """Free-run the model over ``current`` (n_steps, n_runs) from ``tc0`` (n_runs,).

    ``p`` may hold floats or arrays of shape (n_batch, 1) (a batch of parameter sets, e.g. the
    columns of a finite-difference Jacobian); the result is Tc at t_1..t_n of shape
    (n_steps, n_runs) or (n_steps, n_batch, n_runs). Hidden nodes start settled at ``tc0``
    (:func:`tecctl.plant.states.start_hidden`) unless ``hidden0`` gives them. With ``lag_s``
    (a float or an array like the parameters) the result is a sensor following Tc with that
    first-order lag, starting at ``tc0``.
    """
    shape = np.broadcast_shapes(np.shape(tc0), np.shape(lag_s) if lag_s is not None else (),
                                *(np.shape(v) for k, v in p.to_dict().items() if k != "junction"))
    # the matrix form of the same RK4 (few, larger numpy operations): a free run's arrays are
    # small, (n_batch, n_runs), so per-operation overhead is the cost, several times less than
    # the elementwise right-hand side's (benchmarks/plant.py measures the ratio)
    step = make_batch_stepper(p, dt, substeps, batch_shape=shape, lag_s=lag_s)
    tc = np.broadcast_to(tc0, shape).astype(float)
    tm, th = start_hidden(p, tc) if hidden0 is None else hidden0
    rows = [tc, np.broadcast_to(tm, shape), np.broadcast_to(th, shape)]
    x = np.stack(rows if lag_s is None else [*rows, tc])
    read = 0 if lag_s is None else 3
    out = np.empty((current.shape[0], *shape))
    q, ta = p.q_laser, p.t_amb
    for k in range(current.shape[0]):
        x = step(x, current[k], q, ta)
        out[k] = x[read]
    return out


def choose_substeps(p: PlantParams, dt: float) -> int:
    """RK4 substeps per sample so that h <= the fastest time constant (at least 1; checked
    against the 10 ms simulator: < 0.1 mK added error on both presets)."""
    tau = float(np.min(time_constants(p)))
    return max(1, math.ceil(dt / tau))
