"""Closed-loop data as the closed-form surrogates see them, built online: the shared front end of the
drift monitor (:mod:`tecctl.estimate.drift`) and the adaptation (:mod:`tecctl.estimate.adapt`).

:class:`RowStream` turns the loop's per-cycle (measured T_c, actual current) into the rows of
:func:`tecctl.surrogate.features.build_dataset`, with the same recipe: decimated to Δ = the
model's ``lag_s`` (0.5 s), u(t) the mean current over [t, t + Δ), lags one and two Δ back, the
target the central difference (T(t + Δ) − T(t − Δ)) / 2Δ. A row k is complete one Δ after its
instant (its target needs T(t + Δ)). Per control cycle it costs a few float operations; the
row itself is built once every Δ.

:func:`free_run` simulates an ``arx``/``arxk`` model over recorded rows from their measured start
(the T of the first two rows), driven by the recorded currents only, in segments of ``horizon``
rows run side by side: the free-run error of a model over a stretch of data, the one figure
that shows a wrong steady-state gain or load.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Generator
from typing import Any

import numpy as np

#: row columns (tecctl.surrogate.features.COLUMNS) then the target y (K/s) and the time (s)
ROW_FIELDS = ("t", "T", "u", "T_lag1", "u_lag1", "T_lag2", "u_lag2")


class RowStream:
    """Decimated rows of a running loop, kept for the last ``keep`` rows.

    :param lag_s: the model's decimated period Δ (s); a whole number of control periods.
    :param dt: the control period (s).
    :param keep: rows kept (older ones are dropped), shape of :meth:`rows` ≤ (keep, 7).
    """

    def __init__(self, lag_s: float, dt: float, keep: int = 4096) -> None:
        self.k = max(1, round(lag_s / dt))
        self.lag_s = self.k * dt
        self.dt = dt
        self._n = 0  # cycles seen
        self._u_sum = 0.0
        self._temps: deque[float] = deque(maxlen=4)  # T at the last decimated instants
        self._means: deque[float] = deque(maxlen=4)  # mean current over the period after each
        self._times: deque[float] = deque(maxlen=4)
        self.rows: deque[tuple[float, ...]] = deque(maxlen=keep)
        self.targets: deque[float] = deque(maxlen=keep)
        #: rows completed so far (never reset: the index of the next row)
        self.count = 0

    def push(self, t: float, measurement: float, current: float) -> bool:
        """One control cycle: ``measurement`` T_c at ``t`` (°C, s), ``current`` the actual
        current over the period that ended now (A). True when a row was completed."""
        done = False
        n = self._n
        if n > 0:  # the current held over the period (t - dt, t]
            self._u_sum += float(current)
        if n % self.k == 0:  # a decimated instant: the period before it is complete
            self._temps.append(float(measurement))
            self._times.append(float(t))
            if n > 0:
                self._means.append(self._u_sum / self.k)
                self._u_sum = 0.0
                done = self._complete()
        self._n += 1
        return done

    def _complete(self) -> bool:
        # temps end ..., T(k-2), T(k-1), T(k), T(k+1) (just arrived); means[-1] is over [t_k, t_k+1)
        if len(self._temps) < 4 or len(self._means) < 3:
            return False
        tm2, tm1, t0, tp1 = self._temps[-4], self._temps[-3], self._temps[-2], self._temps[-1]
        um2, um1, u0 = self._means[-3], self._means[-2], self._means[-1]
        # means[-1] is the mean over [t(k), t(k+1)): the row's u; the others its lags
        self.rows.append((self._times[-2], t0, u0, tm1, um1, tm2, um2))
        self.targets.append((tp1 - tm1) / (2.0 * self.lag_s))
        self.count += 1
        return True

    def last(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The newest ``n`` rows (n, 7) and their targets (n,)."""
        n = min(n, len(self.rows))
        rows = np.array(list(self.rows)[-n:], dtype=float).reshape(n, len(ROW_FIELDS))
        return rows, np.array(list(self.targets)[-n:], dtype=float)


def columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Rows (..., 7) as the column mapping the surrogates predict from."""
    return {k: rows[..., j] for j, k in enumerate(ROW_FIELDS)}


def predict(model: Any, rows: np.ndarray, coef: np.ndarray | None = None) -> np.ndarray:
    """dT/dt (K/s) of an ``arx``/``arxk`` :class:`~tecctl.surrogate.efficient.EfficientModel`
    on ``rows`` (..., 7), with its linear part's coefficients replaced by ``coef`` if given."""
    cols = columns(rows)
    from tecctl.surrogate.efficient_model import base_matrix

    z = (base_matrix(model.base_names, cols, model.t_amb) - model.base_mean) / model.base_std
    w = model.coef if coef is None else coef
    return np.asarray(z @ w + model.correction(cols))


def regressors(model: Any, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z, g): the standardised linear regressors (n, n_coef) and the kernel correction (n,) of
    ``model`` on ``rows`` (n, 7): its prediction is z @ coef + g."""
    from tecctl.surrogate.efficient_model import base_matrix

    cols = columns(rows)
    z = (base_matrix(model.base_names, cols, model.t_amb) - model.base_mean) / model.base_std
    return z, np.asarray(model.correction(cols))


def free_run(model: Any, rows: np.ndarray, horizon: int, coef: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Free-run T (°C) of ``model`` over ``rows`` (n, 7) in consecutive segments of ``horizon``
    rows, each started from its measured T and lags and then driven by the recorded currents
    only: returns (simulated T, measured T), both shape (n_segments, horizon) (a trailing part
    shorter than ``horizon`` is left out). The step is the central stencil's mean slope,
    T(k+1) = T(k) + Δ·ŷ(k): forward, so it stays stable on a dissipative model."""
    steps = free_run_steps(model, rows, horizon, coef)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def free_run_steps(model: Any, rows: np.ndarray, horizon: int, coef: np.ndarray | None = None
                   ) -> Generator[None, None, tuple[np.ndarray, np.ndarray]]:
    """:func:`free_run` one model step at a time: yields after each step (one prediction on
    n_segments rows), returns what :func:`free_run` returns. The adaptation advances it a step
    per control cycle, so no cycle pays for a whole free run."""
    n_seg = len(rows) // horizon
    if n_seg == 0:
        return np.zeros((0, horizon)), np.zeros((0, horizon))
    seg = rows[:n_seg * horizon].reshape(n_seg, horizon, len(ROW_FIELDS))
    lag = float(model.lag_s)
    sim = np.empty((n_seg, horizon))
    x = seg[:, 0, :].copy()
    for j in range(horizon):
        sim[:, j] = x[:, 1]
        if j + 1 == horizon:
            break
        y = predict(model, x, coef)
        nxt = seg[:, j + 1, :].copy()
        nxt[:, 1] = x[:, 1] + lag * y  # T
        nxt[:, 3] = x[:, 1]  # T_lag1 <- simulated T
        nxt[:, 5] = x[:, 3]  # T_lag2 <- simulated T_lag1
        x = nxt
        yield
    return sim, seg[:, :, 1]


def rmse_k(sim: np.ndarray, meas: np.ndarray) -> float:
    """RMS (K) of a free run's error (NaN when it is empty)."""
    if sim.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean((sim - meas) ** 2)))


def free_run_rmse_k(model: Any, rows: np.ndarray, horizon: int,
                    coef: np.ndarray | None = None) -> float:
    """RMS (K) of the free-run error of :func:`free_run` (NaN when no full segment fits)."""
    return rmse_k(*free_run(model, rows, horizon, coef))
