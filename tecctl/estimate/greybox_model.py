"""The grey-box model's pieces: the result, the output-error problem, the free-run error and the
validation verdict (:mod:`tecctl.estimate.greybox` documents the method; the structure search,
:mod:`tecctl.estimate.search`, builds on these, and :func:`tecctl.estimate.greybox.identify`
runs it)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from tecctl.estimate.greybox_analysis import (
    AMBIENT_PRIOR_K,
    LIN_PARAMS,
)
from tecctl.estimate.segments import Batch, Segment, make_batch
from tecctl.log.loader import RunTiming
from tecctl.plant.freerun import simulate_batch
from tecctl.plant.params import PlantParams
from tecctl.plant.statemodel import (
    StateModel,
    ThreeNodeModel,
    model_from_dict,
    simulate_lagged,
)

#: the sensor-lag time constant (s), fitted in log space by the lagged structures
LAG_PARAM = "lag_s"


VERBOSE = 0
#: ``progress(stage, fraction)``: the search reports its stages through it
Progress = Callable[[str, float], None]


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
                     dt: float, substeps: int, starts: list[RunTiming] | None = None
                     ) -> dict[str, float]:
    """Free-run RMSE (mK) of the model over whole runs, against measured (and true) Tc
    (``starts``: :func:`tecctl.estimate.segments.make_batch`)."""
    if not indices:
        return {"measured": float("nan")}
    batch = make_batch(runs, [Segment(k, len(runs[k]["t_s"])) for k in indices], starts)
    sim = simulate_batch(p, batch.tc0, batch.current, dt, substeps)
    m = batch.mask
    out = {"measured": float(1e3 * np.sqrt(np.mean((sim[m] - batch.meas[m]) ** 2)))}
    if batch.truth is not None:
        out["truth"] = float(1e3 * np.sqrt(np.mean((sim[m] - batch.truth[m]) ** 2)))
    return out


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
