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
    Any other controller with its measurement replaced by the estimator's filtered Tc (for
    ``pinn+pid`` / ``nn+pid`` the surrogate's lag inputs come from the filtered Tc too).

Both need the grey-box model that ``tecctl fit`` stores in the artifact
(:func:`tecctl.surrogate.artifact.load_greybox`). Diagnostics per cycle in ``.last``:
``tc_est``, ``tm_est``, ``th_est`` (°C) and ``q_dist_w`` (W); the loop collects the hidden-node
estimates and, on ``sim``, scores them against the true nodes (``tm_est_rmse_mk``,
``th_est_rmse_mk``).

Noise defaults (those of :mod:`tecctl.estimate.kalman`): measurement 2 mK (the simulator's
sensor), process 1e-3 K/√s on each node, 3e-3 W/√s on the heat-load random walk.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tecctl.control.controllers import Controller, Gains, HybridController, LagHistory, RateModel
from tecctl.estimate.kalman import EkfEstimator, UkfEstimator, make_estimator
from tecctl.plant.params import PlantParams
from tecctl.plant.threenode import make_stepper, rest_hidden, time_constants

ESTIMATORS = ("ukf", "ekf")
ESTIMATED_CONTROLLERS = ("ukf+ff+pid", "ekf+ff+pid")

Estimator = UkfEstimator | EkfEstimator


def settled_hidden(params: PlantParams, tc: float, current: float) -> tuple[float, float]:
    """(Tm, Th) in equilibrium with the cold side at ``tc`` driven by ``current`` (the m and h
    balances with Tc pinned, :func:`tecctl.plant.states.rest_hidden`): the loop starts settled."""
    return rest_hidden(params, tc, current, fallback_to_rest=True)


class StateEstimate:
    """An estimator bound to a controller: reset at the loop's start, stepped once per cycle."""

    def __init__(self, kind: str, params: PlantParams, **noise: Any) -> None:
        self.kind = kind
        self.params = params
        self.est: Estimator = make_estimator(kind, params, **noise)

    def reset(self, measurement: float, current: float) -> None:
        tm, th = settled_hidden(self.params, measurement, current)
        self.est.reset(measurement, tm, th)

    def step(self, measurement: float, current: float, dt: float) -> float:
        """Filter this cycle's measurement; returns the filtered Tc."""
        return float(self.est.step(measurement, current, dt)[0])

    def diagnostics(self) -> dict[str, float]:
        x = self.est.x
        return {"tc_est": float(x[0]), "tm_est": float(x[1]), "th_est": float(x[2]),
                "q_dist_w": float(x[3])}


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

    def __init__(self, params: PlantParams, state: StateEstimate, dt: float,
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
        tc, tm, th, qd = self.state.est.x.tolist()
        return np.asarray((self._step(tc, tm, th, u, self.q0 + qd, self.ta)[0] - tc) / self.h)

    def coefficients(self) -> tuple[float, float, float]:
        """(a, b, c) with rate(u) = a + b·u + c·u², at the present estimate (cached per cycle)."""
        x = self.state.est.x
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
    the estimated state, with the PID, the blend and the reference trajectory on filtered Tc."""

    def __init__(self, kind: str, params: PlantParams, gains: Gains | None = None,
                 dt: float = 0.01, horizon_s: float | None = None, **noise: Any) -> None:
        self.state = StateEstimate(kind, params, **noise)
        limit = (gains or Gains()).limit_a
        super().__init__(GreyBoxRateModel(params, self.state, dt, limit, horizon_s),
                         f"{kind}+ff+pid", gains, dt=dt)

    def reset(self, measurement: float, current: float) -> None:
        self.state.reset(measurement, current)
        super().reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        tc_f = self.state.step(measurement, current, dt)
        u = super().update(setpoint, tc_f, current, dt)
        self.last.update(self.state.diagnostics())
        return u


class FilteredController(Controller):
    """Any controller run on the estimator's filtered Tc instead of the raw measurement."""

    def __init__(self, inner: Controller, kind: str, params: PlantParams, **noise: Any) -> None:
        super().__init__()
        self.inner = inner
        self.state = StateEstimate(kind, params, **noise)
        self.name = f"{inner.name}+{kind}"

    def reset(self, measurement: float, current: float) -> None:
        self.state.reset(measurement, current)
        self.inner.reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        tc_f = self.state.step(measurement, current, dt)
        u = self.inner.update(setpoint, tc_f, current, dt)
        self.last = {**self.inner.last, **self.state.diagnostics()}
        return u


def _greybox_params(models: dict[str, Any], name: str) -> PlantParams:
    gb = models.get("greybox")
    if gb is None:
        from tecctl.errors import ConfigError

        raise ConfigError(f"controller {name!r} needs the identified three-node model: --model DIR "
                          "from a `tecctl fit` run without --no-greybox")
    return gb if isinstance(gb, PlantParams) else gb.params


def make_estimated_controller(name: str, models: dict[str, Any], gains: Gains | None = None,
                              dt: float = 0.01) -> Controller:
    """``ukf+ff+pid`` / ``ekf+ff+pid``. ``models["greybox"]``: a GreyBoxResult or PlantParams;
    ``models["estimator_options"]``: keyword arguments of the estimator (noise settings)."""
    kind = name.split("+")[0]
    return EstimatedHybridController(kind, _greybox_params(models, name), gains, dt=dt,
                                     **models.get("estimator_options", {}))


def with_estimator(ctrl: Controller, kind: str, models: dict[str, Any]) -> Controller:
    """``ctrl`` on filtered Tc (``--estimator``); an estimator-fed controller is returned as is
    when its own estimator is ``kind`` (a different one is an error)."""
    from tecctl.errors import ConfigError

    if kind not in ESTIMATORS:
        raise ConfigError(f"--estimator {kind!r}: choose one of {', '.join(ESTIMATORS)}")
    if isinstance(ctrl, EstimatedHybridController):
        if ctrl.state.kind != kind:
            raise ConfigError(f"controller {ctrl.name!r} has its own estimator; it does not take "
                              f"--estimator {kind}")
        return ctrl
    return FilteredController(ctrl, kind, _greybox_params(models, ctrl.name),
                              **models.get("estimator_options", {}))
