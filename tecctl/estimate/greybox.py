"""Grey-box identification of the three-node plant from a sweep log (output-error least squares).

The model is :mod:`tecctl.plant.threenode` itself. Its parameters are fitted so that the model,
*free-running* over the logged current of each run, reproduces the measured cold-side temperature
(``scipy.optimize.least_squares``, bounded, ``soft_l1`` loss). Nothing is regressed on noisy
derivatives and the hidden nodes are never needed as data.

Choices, and why:

* **Initial state.** Every run of a sweep starts settled at its initial cold-side temperature:
  on ``sim`` the driver puts the module in the steady state that the holding current keeps at the
  run's ``initial_tc`` (:meth:`SimDriver.start_run`), or, where no current within
  :data:`~tecctl.plant.states.HOLD_BRACKET_A` holds it, the
  hidden nodes at rest (I = 0) around a pinned cold side; a board held at its start by its own
  loop is in the first state too. Each simulated run therefore starts with ``Tc`` = the first
  measured ``Tc`` and ``Tm``, ``Th`` of that settled state *under the candidate parameters*
  (:func:`tecctl.plant.states.start_hidden`, a batched Newton solve of the three balances for
  (I, Tm, Th) with ``Tc`` pinned). No per-run
  initial states are estimated. (Assuming rest everywhere instead costs ~80 mK of free-run
  validation error on the paper preset's calibration sweep: runs start up to 15 K from ambient.)
* **Speed.** All runs (or budget segments) are simulated at once as padded numpy arrays; the
  finite-difference Jacobian is simulated as one more batch axis (parameters x runs), so one
  Jacobian costs about one simulation. Integration runs at the sample period with
  ``substeps`` RK4 steps chosen from the prior's fastest time constant (checked against the
  simulator's 10 ms truth in the tests).
* **Parametrisation and identifiability.** With one sensor, scaling every capacitance,
  conductance, the Seebeck coefficient, the resistance and the heat load by the same factor leaves
  every temperature trajectory unchanged: that direction is exactly unidentifiable. It shows up as
  a zero singular value of the scaled sensitivity matrix (reported), and it is removed by fixing
  ``alpha_ref`` at the datasheet (preset) value. The remaining physical parameters are fitted in
  log space (relative changes, positive by construction) plus an additive ambient offset, with a
  weak log-normal prior toward the preset (``prior_sigma``) so that weakly identified directions
  stay bounded. Fixed as properties of the preset family: the junction topology, ``g_ca``, the
  temperature-coefficient shapes ``alpha_k1/k2``, ``r_k1/k2``. The report lists singular values,
  per-parameter standard errors and the directions judged unidentifiable.
* **Budget.** A budget is a fraction of the sweep's samples, taken as contiguous segments: run
  prefixes (which start settled, so their initial state is known) from runs drawn by ``seed``.

Layout: segment selection and batching in :mod:`tecctl.estimate.segments`, the free run in
:mod:`tecctl.plant.freerun`, the parametrisation and identifiability analysis in
:mod:`tecctl.estimate.greybox_analysis`; here the problem, the solver and the result.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from tecctl.estimate.greybox_analysis import (
    ALL_PARAMS,
    AMBIENT_PRIOR_K,
    FIXED_BY_FAMILY,
    LIN_PARAMS,
    LOG_PARAMS,
    SCALE_PARAM,
    UNIDENTIFIABLE_REL,
    WEAK_SE,
    param_errors,
)
from tecctl.estimate.segments import Batch, Segment, make_batch, select_segments
from tecctl.log.loader import SweepLog
from tecctl.plant.freerun import choose_substeps, simulate_batch
from tecctl.plant.params import PlantParams, get_preset
from tecctl.plant.statemodel import (
    StateModel,
    ThreeNodeModel,
    model_from_dict,
    simulate_lagged,
)
from tecctl.plant.states import HOLD_BRACKET_A, start_hidden

#: the sensor-lag time constant (s), fitted in log space by the lagged structures
LAG_PARAM = "lag_s"

# Re-exported: callers (tests, benchmarks, fit reports) import these from here.
__all__ = ["ALL_PARAMS", "FIXED_BY_FAMILY", "HOLD_BRACKET_A", "LIN_PARAMS", "LOG_PARAMS",
           "SCALE_PARAM", "UNIDENTIFIABLE_REL", "WEAK_SE", "Batch", "GreyBoxProblem",
           "GreyBoxResult", "Segment", "choose_substeps", "free_run_rmse_mk", "identify",
           "make_batch", "param_errors", "select_segments", "simulate_batch"]

VERBOSE = 0
#: ``progress(stage, fraction)``: the search reports its stages through it
Progress = Callable[[str, float], None]
# old private names, kept for existing imports
_make_batch = make_batch
_settled_hidden = start_hidden


@dataclass
class GreyBoxResult:
    """An identified three-node model, with how it was found and how good it is."""

    params: PlantParams
    validation_rmse_mk: float
    fraction_used: float
    identifiability: dict[str, Any]
    param_errors: dict[str, float] | None = None
    fit: dict[str, Any] = field(default_factory=dict)
    #: the verdict on the held-out free run (see :func:`validation_verdict`); an artifact
    #: written before it existed has none and counts as not validated
    validation: dict[str, Any] = field(default_factory=dict)
    #: the model that serves the MPC and the Kalman filters (:func:`tecctl.plant.statemodel.
    #: model_from_dict`); empty in an artifact written before the search: ``params`` serves
    model: dict[str, Any] = field(default_factory=dict)

    @property
    def structure(self) -> str:
        """The serving model's structure ("threenode-junction-m", "lti-4", ...)."""
        return str(self.model.get("structure", f"threenode-junction-{self.params.junction}"))

    def state_model(self) -> StateModel:
        """The serving model through the consumers' protocol."""
        return model_from_dict(self.model) if self.model else ThreeNodeModel(self.params)

    @property
    def validated(self) -> bool:
        """True only when the held-out free-run RMSE is within ``limit_ratio`` x the sensor
        noise: the one flag every model-based consumer (MPC, acceptance, bounds) must check."""
        return bool(self.validation.get("ok", False))

    def to_dict(self) -> dict[str, Any]:
        return {"params": self.params.to_dict(), "validation_rmse_mk": self.validation_rmse_mk,
                "fraction_used": self.fraction_used, "identifiability": self.identifiability,
                "param_errors": self.param_errors, "fit": self.fit,
                "validation": self.validation, "model": self.model}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GreyBoxResult:
        return cls(params=PlantParams.from_dict(d["params"]),
                   validation_rmse_mk=float(d["validation_rmse_mk"]),
                   fraction_used=float(d["fraction_used"]),
                   identifiability=dict(d["identifiability"]),
                   param_errors=None if d.get("param_errors") is None else
                   {k: float(v) for k, v in d["param_errors"].items()},
                   fit=dict(d.get("fit", {})),
                   validation=dict(d.get("validation") or {}),
                   model=dict(d.get("model") or {}))


class GreyBoxProblem:
    """Residuals and a batched forward-difference Jacobian of the output-error fit."""

    def __init__(self, prior: PlantParams, batch: Batch, dt: float, substeps: int,
                 noise_k: float, prior_sigma: float, names: tuple[str, ...],
                 lag0: float = 0.3) -> None:
        self.prior = prior
        self.batch = batch
        self.dt = dt
        self.substeps = substeps
        self.noise = noise_k
        self.prior_sigma = prior_sigma
        self.names = names
        self.sigmas = np.array([AMBIENT_PRIOR_K if n in LIN_PARAMS else prior_sigma
                                for n in names])
        self.x0 = np.zeros(len(names))
        self._cache: tuple[bytes, np.ndarray] | None = None
        self.n_sims = 0
        self.lag0 = lag0

    def params_of(self, x: np.ndarray) -> PlantParams:
        """x: (n_par,) or (n_par, n_batch): log-ratios to the prior / additive offsets."""
        kw: dict[str, Any] = {}
        for k, n in enumerate(self.names):
            if n == LAG_PARAM:
                continue
            v = np.asarray(x[k], dtype=float)
            base = getattr(self.prior, n)
            val = base + v if n in LIN_PARAMS else base * np.exp(v)
            kw[n] = val[..., None] if val.ndim else float(val)
        return replace(self.prior, **kw)

    def _sim(self, xs: np.ndarray) -> np.ndarray:
        """Simulated Tc for each column of ``xs`` (n_par, n_batch) -> (n_steps, n_batch, n_runs)."""
        self.n_sims += xs.shape[1]
        p = self.params_of(xs)
        if LAG_PARAM in self.names:
            lag = self.lag_of(xs)
            sim = simulate_lagged(p, lag, self.batch.tc0, self.batch.current, self.dt,
                                  self.substeps)
        else:
            sim = simulate_batch(p, self.batch.tc0, self.batch.current, self.dt, self.substeps)
        # a candidate far from the data may blow up the integrator: a large finite residual
        # steers the solver back instead of stopping it
        return np.nan_to_num(np.clip(sim, -1e3, 1e3), nan=1e3)

    def lag_of(self, x: np.ndarray) -> Any:
        """The sensor lag (s) of ``x`` (float, or (n_batch, 1) for a batch of columns)."""
        v = np.asarray(x[self.names.index(LAG_PARAM)], dtype=float)
        val = self.lag0 * np.exp(v)
        return val[..., None] if val.ndim else float(val)

    def _resid_from_sim(self, sim: np.ndarray) -> np.ndarray:
        """(n_steps, [n_batch,] n_runs) -> data residuals (n_points, [n_batch]) in noise units."""
        m = self.batch.mask
        if sim.ndim == 2:
            return (sim[m] - self.batch.meas[m]) / self.noise
        return ((sim - self.batch.meas[:, None, :]) / self.noise).transpose(0, 2, 1)[m]

    def _prior_resid(self, x: np.ndarray) -> np.ndarray:
        return x / self.sigmas

    def residuals(self, x: np.ndarray) -> np.ndarray:
        key = x.tobytes()
        if self._cache is not None and self._cache[0] == key:
            data = self._cache[1]
        else:
            data = self._resid_from_sim(self._sim(x[:, None])[:, 0, :])
            self._cache = (key, data)
        return np.concatenate([data, self._prior_resid(x)])

    def jacobian(self, x: np.ndarray, h: float = 1e-5, central: bool = False) -> np.ndarray:
        n = len(x)
        if central:
            xs = np.concatenate([x[:, None] + h * np.eye(n), x[:, None] - h * np.eye(n)], axis=1)
            r = self._resid_from_sim(self._sim(xs))
            jd = (r[:, :n] - r[:, n:]) / (2 * h)
        else:
            xs = np.concatenate([x[:, None], x[:, None] + h * np.eye(n)], axis=1)
            r = self._resid_from_sim(self._sim(xs))
            self._cache = (x.tobytes(), r[:, 0].copy())
            jd = (r[:, 1:] - r[:, :1]) / h
        return np.vstack([jd, np.diag(1.0 / self.sigmas)])


def free_run_rmse_mk(p: PlantParams, runs: list[dict[str, np.ndarray]], indices: list[int],
                     dt: float, substeps: int) -> dict[str, float]:
    """Free-run RMSE (mK) of the model over whole runs, against measured (and true) Tc."""
    if not indices:
        return {"measured": float("nan")}
    batch = make_batch(runs, [Segment(k, len(runs[k]["t_s"])) for k in indices])
    sim = simulate_batch(p, batch.tc0, batch.current, dt, substeps)
    m = batch.mask
    out = {"measured": float(1e3 * np.sqrt(np.mean((sim[m] - batch.meas[m]) ** 2)))}
    if batch.truth is not None:
        out["truth"] = float(1e3 * np.sqrt(np.mean((sim[m] - batch.truth[m]) ** 2)))
    return out


def identify(log: SweepLog, budget: float | None = None, seed: int = 0,
             holdout_fraction: float = 0.2, prior: PlantParams | str | None = None,
             noise_k: float = 0.002, prior_sigma: float = 1.0, max_nfev: int = 40,
             substeps: int | None = None, progress: Progress | None = None,
             quick: bool = False) -> GreyBoxResult:
    """Identify a model of the module behind ``log`` by a structure and multi-start search
    (:func:`tecctl.estimate.search.search`): nothing here reads the log's ``preset``.

    :param budget: fraction of the sweep's samples to fit on (contiguous run prefixes), or None
        for every training run.
    :param seed: seeds the holdout, the segment choice and the perturbed starts.
    :param holdout_fraction: fraction of runs held out for the free-run validation (the ranking
        of the candidates and the verdict).
    :param prior: an extra three-node start (preset name or parameters) beside the library's.
    :param noise_k: sensor noise (K) scaling the residuals (and the ``soft_l1`` knee at 3 sigma).
    :param prior_sigma: width (log units) of the weak prior toward each candidate's start.
    :param max_nfev: evaluations of each refined fit (the screening uses a fraction).
    :param progress: ``progress(stage, fraction)`` callback.
    :param quick: the narrow candidates only (see :func:`tecctl.estimate.search.search`).
    """
    from tecctl.estimate.search import search

    extra = None if prior is None else (get_preset(prior) if isinstance(prior, str) else prior)
    return search(log, budget=budget, seed=seed, holdout_fraction=holdout_fraction,
                  extra_start=extra, noise_k=noise_k, prior_sigma=prior_sigma,
                  max_nfev=max_nfev, substeps=substeps, progress=progress, quick=quick)


#: a model is validated when its held-out free-run RMSE is within this multiple of the noise
VALIDATION_LIMIT_RATIO = 3.0


def sensor_noise_k(runs: list[dict[str, np.ndarray]]) -> float:
    """Sensor noise (K, 1 sigma) estimated from the measured Tc itself, whatever the plant.

    The robust spread (MAD) of fourth differences, taken where the commanded current is constant
    over the five samples: white noise of sigma gives sqrt(70)·sigma there, and a smooth thermal
    response with a held current barely contributes (a few-percent bias on the presets against
    the simulator's known 2 mK, where second differences read 10-50 % high)."""
    kernel = np.array([1.0, -4.0, 6.0, -4.0, 1.0])
    held, every = [], []
    for r in runs:
        tc = np.asarray(r["tc_c"], dtype=float)
        if len(tc) < len(kernel):
            continue
        d4 = np.convolve(tc, kernel, mode="valid")
        cmd = np.lib.stride_tricks.sliding_window_view(np.asarray(r["i_set_a"], dtype=float), 5)
        every.append(d4)
        held.append(d4[np.ptp(cmd, axis=1) == 0.0])
    d = np.concatenate(held) if sum(len(h) for h in held) >= 200 else np.concatenate(every or [np.zeros(1)])
    mad = float(np.median(np.abs(d - np.median(d))))
    return max(1.4826 * mad / math.sqrt(70.0), 1e-5)


def validation_verdict(free_run_rmse_mk: float, noise_k: float,
                       limit_ratio: float = VALIDATION_LIMIT_RATIO) -> dict[str, Any]:
    """``ok`` only for a finite held-out free-run RMSE within ``limit_ratio`` x the noise."""
    noise_mk = 1e3 * noise_k
    limit = limit_ratio * noise_mk
    if not math.isfinite(free_run_rmse_mk):
        ok, reason = False, "no held-out run to validate on"
    elif free_run_rmse_mk <= limit:
        ok, reason = True, f"free-run RMSE {free_run_rmse_mk:.2f} mK <= {limit_ratio:g} x noise {noise_mk:.2f} mK"
    else:
        ok, reason = False, (f"free-run RMSE {free_run_rmse_mk:.1f} mK > {limit_ratio:g} x noise "
                             f"{noise_mk:.2f} mK = {limit:.1f} mK")
    return {"ok": ok, "free_run_rmse_mk": free_run_rmse_mk, "noise_mk": noise_mk,
            "limit_ratio": limit_ratio, "limit_mk": limit, "reason": reason}
