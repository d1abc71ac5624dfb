"""Estimator-fed controllers: a Kalman filter over the identified three-node model in the loop.

``ukf+ff+pid`` / ``ekf+ff+pid`` (:class:`EstimatedHybridController`)
    Every cycle the estimator (:mod:`tecctl.estimate.kalman`, state Tc, Tm, Th and a heat-load
    disturbance q_dist) takes the measured Tc and the board's actual current of the last period.
    The hybrid machinery of :class:`~tecctl.control.controllers.HybridController` is reused as is
    (the ReferenceModel trajectory, the bounded inversion, the paper's blend and its PID), fed
    the *filtered* Tc instead of the raw measurement, with a feedforward model that is the
    identified three-node model at the estimated state (:class:`GreyBoxRateModel`): the current
    within ±limit whose model dTc/dt, with the estimated disturbance added to the heat load,
    equals the trajectory's desired rate.

``pid+ukf``, ``pinn+pid+ukf``, … (:class:`FilteredController`, ``tecctl control --estimator``)
    Any controller without an estimator of its own, with its measurement replaced by the
    estimator's filtered Tc (for ``pinn+pid`` / ``nn+pid`` the surrogate's lag inputs come from
    the filtered Tc too).

Neither builds its estimator: a :class:`StateEstimate` is built beside the controller
(:func:`tecctl.control.registry.build_controller`) and handed to it, so a loop has one filter.

Both need the grey-box model that ``tecctl fit`` stores in the artifact
(:func:`tecctl.surrogate.artifact.load_greybox`). Diagnostics per cycle in ``.last``:
``tc_est``, ``tm_est``, ``th_est`` (°C), ``q_dist_w`` (W) and ``nis_avg`` (the filter's normalised
innovation squared, averaged over 0.1 s: ≈ 1 on a well-modelled plant; read by the supervisor's
innovation watch, :mod:`tecctl.control.supervisor`); the loop collects the hidden-node
estimates and, on ``sim``, scores them against the true nodes (``tm_est_rmse_mk``,
``th_est_rmse_mk``).

Noise defaults (those of :mod:`tecctl.estimate.kalman`): measurement 2 mK (the simulator's
sensor), process 1e-3 K/√s on each node, 3e-3 W/√s on the heat-load random walk.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tecctl.control.controllers import Controller, Gains
from tecctl.control.hybrid import HybridController, LagHistory, RateModel
from tecctl.control.registry import (
    ESTIMATORS,
    GREYBOX,
    ControllerResources,
    ControllerSpec,
    StateEstimator,
    register,
)
from tecctl.errors import ConfigError
from tecctl.estimate.kalman import EkfEstimator, UkfEstimator, make_estimator
from tecctl.plant.params import PlantParams
from tecctl.plant.statemodel import LaggedSensorModel, StateModel, ThreeNodeModel, as_state_model
from tecctl.plant.threenode import make_stepper, rest_hidden, time_constants

ESTIMATED_CONTROLLERS = tuple(f"{kind}+ff+pid" for kind in ESTIMATORS)

Estimator = UkfEstimator | EkfEstimator


def settled_hidden(params: PlantParams, tc: float, current: float) -> tuple[float, float]:
    """(Tm, Th) in equilibrium with the cold side at ``tc`` driven by ``current`` (the m and h
    balances with Tc pinned, :func:`tecctl.plant.states.rest_hidden`): the loop starts settled."""
    return rest_hidden(params, tc, current, fallback_to_rest=True)


class StateEstimate:
    """An estimator bound to a controller: reset at the loop's start, stepped once per cycle.

    ``params``: the three-node parameters, or any serving model of the protocol (a sensor-lagged
    network, the LTI fallback); :attr:`model` is it through the protocol."""

    def __init__(self, kind: str, params: PlantParams | StateModel, **noise: Any) -> None:
        self.kind = kind
        self.params = params
        self.model = as_state_model(params)
        self.est: Estimator = make_estimator(kind, params, **noise)
        self.nis_avg = 1.0
        # where the physical nodes sit in the state, for the hidden-node diagnostics
        self._nodes = ((1, 2) if isinstance(self.model, ThreeNodeModel) else
                       (2, 3) if isinstance(self.model, LaggedSensorModel) else None)

    def reset(self, measurement: float, current: float) -> None:
        if isinstance(self.model, ThreeNodeModel):
            tm, th = settled_hidden(self.model.params, measurement, current)
            self.est.reset(measurement, tm, th)
        else:  # the model's own settled state at the measurement
            self.est.reset(measurement, current=current)
        self.nis_avg = 1.0

    def step(self, measurement: float, current: float, dt: float) -> float:
        """Filter this cycle's measurement; returns the filtered Tc."""
        tc = float(self.est.step(measurement, current, dt)[0])
        # the normalised innovation squared y²/S, averaged as the adaptive filter does (the
        # same formula and time constant, so equal to its own where it keeps one; a fixed-Q
        # filter keeps none): what the supervisor's innovation watch reads
        flt = self.est.ekf if isinstance(self.est, EkfEstimator) else self.est.ukf
        nis = float(flt.y[0]) ** 2 / float(flt.S[0, 0])
        self.nis_avg += (dt / (self.est.nis_tau_s + dt)) * (nis - self.nis_avg)
        return tc

    @property
    def x(self) -> np.ndarray:
        """The posterior: (Tc, Tm, Th in °C, q_dist in W), shape (4,), on the three-node model;
        the model's n states then q_dist, shape (n + 1,), on another."""
        return self.est.x

    def diagnostics(self) -> dict[str, float]:
        x = self.est.x
        out = {"tc_est": float(x[0])}
        if self._nodes is not None:  # the mid and hot nodes, scored against the true ones on sim
            out.update(tm_est=float(x[self._nodes[0]]), th_est=float(x[self._nodes[1]]))
        out["q_dist_w"] = float(x[-1])
        out["nis_avg"] = self.nis_avg
        return out


class GreyBoxRateModel(RateModel):
    """The identified three-node model at the estimator's posterior state as the feedforward's
    rate model: the mean dTc/dt over ``horizon_s`` (default: one control period) with a candidate
    current held, from (Tc, Tm, Th) estimated and the heat load q_laser + q_dist.

    As a function of the held current this is a smooth, nearly quadratic curve (exactly
    quadratic for the instantaneous rate: Peltier ∝ I, Joule ∝ I²), so each cycle it is
    evaluated at three currents (−limit, 0, +limit; three RK4 steps on floats) and the inversion
    searches the quadratic through them: within 1e-3 K/s of the exact curve over ±1.5 A on the
    paper preset (whose span is ~19 K/s; a tracking pull of 1e-3 K/s is 0.15 mK of error), at
    a fraction of the cost of stepping every candidate. (A junction-'m' module
    needs a horizon of the order of its cold-node time constant for the current to show in Tc.)
    """

    def __init__(self, params: PlantParams, state: StateEstimator, dt: float,
                 limit_a: float = 1.5, horizon_s: float | None = None) -> None:
        self.params = params
        self.state = state
        self.lag_s = 0.5  # no lag inputs; only sizes the controller's (unused) history
        self.h = float(dt if horizon_s is None else horizon_s)
        tau = float(np.min(time_constants(params)))
        self.substeps = max(1, math.ceil(self.h / tau))
        self._step = make_stepper(params, self.h, self.substeps)
        self.q0, self.ta = float(params.q_laser), float(params.t_amb)
        self.limit = float(limit_a)
        self._key: tuple[float, ...] = ()
        self._coef = (0.0, 0.0, 0.0)

    def exact(self, u: np.ndarray) -> np.ndarray:
        """The horizon-mean rate stepped for every candidate (reference for the quadratic)."""
        tc, tm, th, qd = self.state.x.tolist()
        return np.asarray((self._step(tc, tm, th, u, self.q0 + qd, self.ta)[0] - tc) / self.h)

    def coefficients(self) -> tuple[float, float, float]:
        """(a, b, c) with rate(u) = a + b·u + c·u², at the present estimate (cached per cycle)."""
        x = self.state.x
        key = (float(x[0]), float(x[1]), float(x[2]), float(x[3]))
        if key != self._key:
            tc, tm, th, qd = key
            q, ta, step, lim = self.q0 + qd, self.ta, self._step, self.limit
            fm, f0, fp = ((step(tc, tm, th, i, q, ta)[0] - tc) / self.h for i in (-lim, 0.0, lim))
            self._coef = (f0, (fp - fm) / (2.0 * lim), (fp + fm - 2.0 * f0) / (2.0 * lim * lim))
            self._key = key
        return self._coef

    def rates(self, u: np.ndarray, t: float, temp: float, history: LagHistory) -> np.ndarray:
        a, b, c = self.coefficients()
        return a + u * (b + c * u)


class EstimatedHybridController(HybridController):
    """``ukf+ff+pid`` / ``ekf+ff+pid``: the paper's blend around the three-node feedforward on
    the estimated state, with the PID, the blend and the reference trajectory on filtered Tc.
    ``state`` is the loop's estimator, built by the caller (its model is the feedforward's)."""

    def __init__(self, state: StateEstimator, gains: Gains | None = None,
                 dt: float = 0.01, horizon_s: float | None = None) -> None:
        self.state = state
        limit = (gains or Gains()).limit_a
        params = state.params
        if not isinstance(params, PlantParams):  # its feedforward steps the three-node network
            if isinstance(params, ThreeNodeModel):
                params = params.params
            else:
                raise ConfigError(f"{state.kind}+ff+pid needs a three-node model; the validated "
                                  f"model is {params.structure} (run `-c mpc` or `-c auto`)")
        super().__init__(GreyBoxRateModel(params, state, dt, limit, horizon_s),
                         f"{state.kind}+ff+pid", gains, dt=dt)

    def reset(self, measurement: float, current: float) -> None:
        self.state.reset(measurement, current)
        super().reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        tc_f = self.state.step(measurement, current, dt)
        u = super().update(setpoint, tc_f, current, dt)
        self.last.update(self.state.diagnostics())
        return u


class FilteredController(Controller):
    """A controller without an estimator of its own, run on ``state``'s filtered Tc instead of
    the raw measurement."""

    def __init__(self, inner: Controller, state: StateEstimator) -> None:
        super().__init__()
        self.inner = inner
        self.state = state
        self.name = f"{inner.name}+{state.kind}"

    def reset(self, measurement: float, current: float) -> None:
        self.state.reset(measurement, current)
        self.inner.reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        tc_f = self.state.step(measurement, current, dt)
        u = self.inner.update(setpoint, tc_f, current, dt)
        self.last = {**self.inner.last, **self.state.diagnostics()}
        return u


def _build_estimated(res: ControllerResources, state: StateEstimator | None) -> Controller:
    assert state is not None  # the registry builds it (spec.estimators is not empty)
    return EstimatedHybridController(state, res.gains, dt=res.dt)


for _kind in ESTIMATORS:
    register(ControllerSpec(
        f"{_kind}+ff+pid", frozenset({GREYBOX}), _build_estimated,
        f"a {_kind.upper()} over the identified three-node model: its feedforward at the "
        "estimated state, blended with the PID on filtered Tc", estimators=(_kind,)))
