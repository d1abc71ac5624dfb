"""Grey-box identification of the three-node plant from a sweep log (output-error least squares).

The model is :mod:`tecctl.plant.threenode` itself. Its parameters are fitted so that the model,
*free-running* over the logged current of each run, reproduces the measured cold-side temperature
(``scipy.optimize.least_squares``, bounded, ``soft_l1`` loss). Nothing is regressed on noisy
derivatives and the hidden nodes are never needed as data.

Choices, and why:

* **Initial state.** Every run of a sweep starts settled at its initial cold-side temperature:
  on ``sim`` the driver puts the module in the steady state that the holding current keeps at the
  run's ``initial_tc`` (:meth:`SimDriver.start_run`), or, where no current within
  :func:`~tecctl.plant.threenode.holding_current`'s bracket ``HOLD_BRACKET_A`` holds it, the
  hidden nodes at rest (I = 0) around a pinned cold side; a board held at its start by its own
  loop is in the first state too. Each simulated run therefore starts with ``Tc`` = the first
  measured ``Tc`` and ``Tm``, ``Th`` of that settled state *under the candidate parameters*
  (a batched Newton solve of the three balances for (I, Tm, Th) with ``Tc`` pinned). No per-run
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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from tecctl.log.loader import SweepLog
from tecctl.plant.params import PlantParams, get_preset, module_params, prior_preset
from tecctl.plant.threenode import make_rhs, make_stepper, time_constants

#: parameters fitted in log space (relative), in this order
LOG_PARAMS = ("c_c", "c_m", "c_h", "g_cm", "g_mh", "g_ch", "g_ha", "r_ref", "q_laser")
#: parameters fitted additively (K)
LIN_PARAMS = ("t_amb",)
#: the parameter fixed to remove the exact scale symmetry
SCALE_PARAM = "alpha_ref"
#: all physical parameters of the sensitivity analysis (the scale parameter included)
ALL_PARAMS = (*LOG_PARAMS[:7], SCALE_PARAM, *LOG_PARAMS[7:], *LIN_PARAMS)
#: fixed by the preset family (documented in the report)
FIXED_BY_FAMILY = ("junction", "g_ca", "alpha_k1", "alpha_k2", "r_k1", "r_k2")

UNIDENTIFIABLE_REL = 1e-5  # singular value / largest below this: unidentifiable direction
WEAK_SE = 0.05
AMBIENT_PRIOR_K = 0.5  # prior width of the ambient offset (K)  # standard error (log units, ~relative) above this: weakly identified
VERBOSE = 0


@dataclass
class Segment:
    """A contiguous piece of one run: samples ``[0, length)`` of run ``run`` (a run prefix)."""

    run: int
    length: int


@dataclass
class _Batch:
    """Padded arrays of a set of segments: ``current[k, r]`` is held over ``t_k -> t_{k+1}``."""

    tc0: np.ndarray  # (n_runs,)
    current: np.ndarray  # (n_steps, n_runs)
    meas: np.ndarray  # (n_steps, n_runs), measured Tc at t_{k+1}
    mask: np.ndarray  # (n_steps, n_runs) bool
    truth: np.ndarray | None = None  # (n_steps, n_runs) simulator Tc, where known

    @property
    def n_points(self) -> int:
        return int(self.mask.sum())


def _make_batch(runs: list[dict[str, np.ndarray]], segments: list[Segment]) -> _Batch:
    n_steps = max(s.length for s in segments) - 1
    n = len(segments)
    cur = np.zeros((n_steps, n))
    meas = np.zeros((n_steps, n))
    mask = np.zeros((n_steps, n), dtype=bool)
    has_truth = all("sim_tc_c" in runs[s.run] for s in segments)
    truth = np.zeros((n_steps, n)) if has_truth else None
    tc0 = np.zeros(n)
    for j, s in enumerate(segments):
        r = runs[s.run]
        m = s.length - 1
        tc0[j] = r["tc_c"][0]
        cur[:m, j] = r["i_set_a"][:m]
        meas[:m, j] = r["tc_c"][1:s.length]
        mask[:m, j] = True
        if truth is not None:
            truth[:m, j] = r["sim_tc_c"][1:s.length]
    return _Batch(tc0=tc0, current=cur, meas=meas, mask=mask, truth=truth)


def _rest_hidden(p: PlantParams, tc: Any) -> tuple[Any, Any]:
    """(Tm, Th) at rest with Tc pinned and no current (closed form; arrays broadcast)."""
    g_s = p.g_cm * p.g_mh / (p.g_cm + p.g_mh)
    th = ((g_s + p.g_ch) * tc + p.g_ha * p.t_amb) / (g_s + p.g_ch + p.g_ha)
    tm = (p.g_cm * tc + p.g_mh * th) / (p.g_cm + p.g_mh)
    return tm, th


HOLD_BRACKET_A = (-1.5, 0.5)  # threenode.holding_current's bracket (what the simulator uses)


def _settled_hidden(p: PlantParams, tc: Any, bracket: tuple[float, float] = HOLD_BRACKET_A,
                    iters: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(Tm, Th) of the steady state that holds the cold node at ``tc`` (arrays broadcast; ``p``
    may hold arrays): Newton on (I, Tm, Th) with Tc pinned, all elements at once. Where the
    holding current falls outside ``bracket`` (or the solve fails) the hidden nodes are at rest
    around the pinned Tc instead, as the simulator's ``start_run`` does."""
    rhs = make_rhs(p)
    tm_r, th_r = _rest_hidden(p, tc)
    tc = np.asarray(tc, dtype=float)
    shape = np.broadcast_shapes(tc.shape, np.shape(tm_r))
    tc = np.broadcast_to(tc, shape)
    z = np.stack([np.zeros(shape), np.broadcast_to(tm_r, shape), np.broadcast_to(th_r, shape)],
                 axis=-1)
    q, ta = p.q_laser, p.t_amb
    scale = [p.c_c, p.c_m, p.c_h]

    def f(z: np.ndarray) -> np.ndarray:
        d = rhs(tc, z[..., 1], z[..., 2], z[..., 0], q, ta)
        return np.stack([np.broadcast_to(d[k] * scale[k], shape) for k in range(3)], axis=-1)

    eye = 1e-6 * np.eye(3)
    with np.errstate(all="ignore"):
        for _ in range(iters):
            fz = f(z)
            jac = np.stack([(f(z + eye[k]) - fz) / 1e-6 for k in range(3)], axis=-1)
            try:
                dz = np.linalg.solve(jac, -fz[..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            z = z + np.clip(dz, -50.0, 50.0)
        ok = (np.isfinite(z).all(axis=-1) & (np.abs(f(z)).max(axis=-1) < 1e-9)
              & (z[..., 0] >= bracket[0]) & (z[..., 0] <= bracket[1]))
    tm = np.where(ok, z[..., 1], np.broadcast_to(tm_r, shape))
    th = np.where(ok, z[..., 2], np.broadcast_to(th_r, shape))
    return tm, th


def simulate_batch(p: PlantParams, tc0: np.ndarray, current: np.ndarray, dt: float,
                   substeps: int = 1, hidden0: tuple[Any, Any] | None = None) -> np.ndarray:
    """Free-run the model over ``current`` (n_steps, n_runs) from ``tc0`` (n_runs,).

    ``p`` may hold floats or arrays of shape (n_batch, 1) (a batch of parameter sets, e.g. the
    columns of a finite-difference Jacobian); the result is Tc at t_1..t_n of shape
    (n_steps, n_runs) or (n_steps, n_batch, n_runs). Hidden nodes start settled at ``tc0``
    (:func:`_settled_hidden`) unless ``hidden0`` gives them.
    """
    step = make_stepper(p, dt, substeps)
    shape = np.broadcast_shapes(np.shape(tc0), *(np.shape(v) for k, v in p.to_dict().items()
                                                  if k != "junction"))
    tc = np.broadcast_to(tc0, shape).astype(float)
    tm, th = _settled_hidden(p, tc) if hidden0 is None else hidden0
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


def select_segments(runs: list[dict[str, np.ndarray]], budget: float | None, seed: int,
                    holdout_fraction: float, min_segment_s: float = 30.0, period: float = 0.1
                    ) -> tuple[list[Segment], list[int]]:
    """Training segments and held-out run indices, reproducible by ``seed``.

    The holdout is a random ``holdout_fraction`` of the runs. Without a budget every other run is
    used whole. With one, ``budget`` x (all samples of the sweep) are taken as run prefixes of equal
    length (at least ``min_segment_s`` each, shorter only if the run is) from training runs in a
    seeded random order.
    """
    n = len(runs)
    rng = np.random.default_rng(seed)
    order = [int(k) for k in rng.permutation(n)]
    n_hold = min(n - 1, max(1, round(holdout_fraction * n))) if holdout_fraction > 0 else 0
    holdout = sorted(order[:n_hold])
    train = order[n_hold:]
    lengths = {k: len(runs[k]["t_s"]) for k in range(n)}
    if budget is None:
        return [Segment(k, lengths[k]) for k in sorted(train)], holdout
    if not 0.0 < budget <= 1.0:
        raise ValueError(f"budget must be in (0, 1], got {budget}")
    total = sum(lengths.values())
    target = max(2, round(budget * total))
    if target >= sum(lengths[k] for k in train):
        return [Segment(k, lengths[k]) for k in sorted(train)], holdout
    min_len = max(2, round(min_segment_s / period))
    n_seg = max(1, min(len(train), target // min_len))
    seg_len = math.ceil(target / n_seg)
    segments: list[Segment] = []
    remaining = target
    for k in train:
        if remaining <= 1:
            break
        take = min(seg_len, lengths[k], remaining)
        if take < 2:
            continue
        segments.append(Segment(k, take))
        remaining -= take
    return segments, holdout


@dataclass
class GreyBoxResult:
    """An identified three-node model, with how it was found and how good it is."""

    params: PlantParams
    validation_rmse_mk: float
    fraction_used: float
    identifiability: dict[str, Any]
    param_errors: dict[str, float] | None = None
    fit: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"params": self.params.to_dict(), "validation_rmse_mk": self.validation_rmse_mk,
                "fraction_used": self.fraction_used, "identifiability": self.identifiability,
                "param_errors": self.param_errors, "fit": self.fit}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GreyBoxResult:
        return cls(params=PlantParams.from_dict(d["params"]),
                   validation_rmse_mk=float(d["validation_rmse_mk"]),
                   fraction_used=float(d["fraction_used"]),
                   identifiability=dict(d["identifiability"]),
                   param_errors=None if d.get("param_errors") is None else
                   {k: float(v) for k, v in d["param_errors"].items()},
                   fit=dict(d.get("fit", {})))


class _Problem:
    """Residuals and a batched forward-difference Jacobian of the output-error fit."""

    def __init__(self, prior: PlantParams, batch: _Batch, dt: float, substeps: int,
                 noise_k: float, prior_sigma: float, names: tuple[str, ...]) -> None:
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

    def params_of(self, x: np.ndarray) -> PlantParams:
        """x: (n_par,) or (n_par, n_batch): log-ratios to the prior / additive offsets."""
        kw: dict[str, Any] = {}
        for k, n in enumerate(self.names):
            v = np.asarray(x[k], dtype=float)
            base = getattr(self.prior, n)
            val = base + v if n in LIN_PARAMS else base * np.exp(v)
            kw[n] = val[..., None] if val.ndim else float(val)
        return replace(self.prior, **kw)

    def _sim(self, xs: np.ndarray) -> np.ndarray:
        """Simulated Tc for each column of ``xs`` (n_par, n_batch) -> (n_steps, n_batch, n_runs)."""
        self.n_sims += xs.shape[1]
        p = self.params_of(xs)
        return simulate_batch(p, self.batch.tc0, self.batch.current, self.dt, self.substeps)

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


def _identifiability(problem: _Problem, x: np.ndarray, scale_problem: _Problem) -> dict[str, Any]:
    """Singular values of the scaled sensitivity matrix at the solution, with and without the
    scale parameter, standard errors and the unidentifiable / weak directions."""
    out: dict[str, Any] = {}
    # 1) all physical parameters (alpha_ref free): shows the exact scale symmetry
    xa = np.zeros(len(scale_problem.names))
    for k, n in enumerate(scale_problem.names):
        if n in problem.names:
            xa[k] = x[problem.names.index(n)]
    ja = scale_problem.jacobian(xa, h=1e-4, central=True)[: scale_problem.batch.n_points]
    _, sa, vta = np.linalg.svd(ja, full_matrices=False)
    rel_a = sa / sa[0]
    null = [
        {"relative_singular_value": float(rel_a[i]),
         "direction": {n: round(float(vta[i, k]), 4) for k, n in enumerate(scale_problem.names)
                       if abs(vta[i, k]) > 0.05}}
        for i in range(len(sa)) if rel_a[i] < UNIDENTIFIABLE_REL
    ]
    out["all_params"] = {"names": list(scale_problem.names),
                         "singular_values": [float(v) for v in sa],
                         "relative": [float(v) for v in rel_a],
                         "unidentifiable_directions": null}
    # 2) the fitted parametrisation (alpha_ref fixed), data part only
    jf = problem.jacobian(x, h=1e-4, central=True)[: problem.batch.n_points]
    _, sf, vtf = np.linalg.svd(jf, full_matrices=False)
    jtj = jf.T @ jf
    cov = np.linalg.pinv(jtj, rcond=1e-12)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    weak = [n for n, s in zip(problem.names, se, strict=True)
            if (n in LIN_PARAMS and s > 0.05) or (n not in LIN_PARAMS and s > WEAK_SE)]
    smallest = {n: round(float(vtf[-1, k]), 4) for k, n in enumerate(problem.names)
                if abs(vtf[-1, k]) > 0.1}
    out["fitted"] = {
        "names": list(problem.names),
        "singular_values": [float(v) for v in sf],
        "condition_number": float(sf[0] / sf[-1]) if sf[-1] > 0 else float("inf"),
        "weakest_direction": smallest,
        "standard_errors": {n: float(s) for n, s in zip(problem.names, se, strict=True)},
        "standard_error_units": "log (relative) for gains/capacitances, K for t_amb; "
                                "assumes white noise of noise_k",
    }
    out["fixed"] = {SCALE_PARAM: "fixed at the preset (datasheet) value: all C, G, alpha, R and "
                                 "the heat load scale together without changing any trajectory",
                    **{n: "fixed by the preset family" for n in FIXED_BY_FAMILY}}
    out["regularised"] = {"prior": "log-normal toward the preset", "sigma_log": problem.prior_sigma,
                          "weakly_identified": weak}
    return out


def _truth_params(log: SweepLog) -> PlantParams | None:
    """The simulated module: the plant recorded in the log's meta (robust to a preset retuned
    after the sweep), else ``module_params(preset, module)``."""
    if log.meta.get("driver") != "sim":
        return None
    plant = (log.meta.get("device") or {}).get("plant")
    if plant:
        try:
            return PlantParams.from_dict(plant)
        except (TypeError, ValueError):
            pass
    preset, module = log.meta.get("preset"), log.meta.get("module")
    if preset:
        try:
            return module_params(preset, module)
        except ValueError:
            return None
    return None


def param_errors(est: PlantParams, truth: PlantParams) -> dict[str, float]:
    """Relative errors (est/truth - 1) of the physical parameters, the ambient in K, and the same
    relative errors with the scale symmetry removed (every power parameter divided by alpha)."""
    out: dict[str, float] = {}
    scale = est.alpha_ref / truth.alpha_ref
    for n in ALL_PARAMS:
        e, t = getattr(est, n), getattr(truth, n)
        if n in LIN_PARAMS:
            out[f"{n}_k"] = float(e - t)
        else:
            out[n] = float(e / t - 1.0)
            if n != SCALE_PARAM:
                out[f"{n}_per_alpha"] = float(e / t / scale - 1.0)
    return out


def free_run_rmse_mk(p: PlantParams, runs: list[dict[str, np.ndarray]], indices: list[int],
                     dt: float, substeps: int) -> dict[str, float]:
    """Free-run RMSE (mK) of the model over whole runs, against measured (and true) Tc."""
    if not indices:
        return {"measured": float("nan")}
    batch = _make_batch(runs, [Segment(k, len(runs[k]["t_s"])) for k in indices])
    sim = simulate_batch(p, batch.tc0, batch.current, dt, substeps)
    m = batch.mask
    out = {"measured": float(1e3 * np.sqrt(np.mean((sim[m] - batch.meas[m]) ** 2)))}
    if batch.truth is not None:
        out["truth"] = float(1e3 * np.sqrt(np.mean((sim[m] - batch.truth[m]) ** 2)))
    return out


def identify(log: SweepLog, budget: float | None = None, seed: int = 0,
             holdout_fraction: float = 0.2, prior: PlantParams | str | None = None,
             noise_k: float = 0.002, prior_sigma: float = 0.5, max_nfev: int = 40,
             substeps: int | None = None) -> GreyBoxResult:
    """Identify the three-node model of the module behind ``log``.

    :param budget: fraction of the sweep's samples to fit on (contiguous run prefixes), or None
        for every training run.
    :param seed: seeds the holdout and the segment choice.
    :param holdout_fraction: fraction of runs held out for the free-run validation.
    :param prior: preset name or parameters to start from (its junction, g_ca, alpha_ref and
        temperature shapes are kept); default the log's ``preset``, else ``butterfly``.
    :param noise_k: sensor noise (K) scaling the residuals (and the ``soft_l1`` knee at 3 sigma).
    :param prior_sigma: width (log units) of the weak prior toward ``prior``.
    """
    t_start = time.perf_counter()
    if prior is None:
        prior = prior_preset(log.meta.get("preset"))
    base = get_preset(prior) if isinstance(prior, str) else prior
    dt = log.period
    runs = log.runs()
    segments, holdout = select_segments(runs, budget, seed, holdout_fraction, period=dt)
    total = log.n_samples
    used = sum(s.length for s in segments)
    batch = _make_batch(runs, segments)
    ns = choose_substeps(base, dt) if substeps is None else substeps
    names = (*LOG_PARAMS, *LIN_PARAMS)
    problem = _Problem(base, batch, dt, ns, noise_k, prior_sigma, names)
    lo = np.array([-math.log(3.0)] * len(LOG_PARAMS) + [-5.0])
    hi = -lo
    sol = least_squares(problem.residuals, problem.x0, jac=problem.jacobian, bounds=(lo, hi),
                        method="trf", loss="soft_l1", f_scale=3.0, x_scale="jac",
                        max_nfev=max_nfev, xtol=1e-6, ftol=1e-5, verbose=VERBOSE)
    x = sol.x
    est = problem.params_of(x)
    t_fit = time.perf_counter() - t_start
    # the symmetry analysis frees alpha_ref (and g_ca when the family has one) on top of the fit
    scale_names = ALL_PARAMS + (("g_ca",) if base.g_ca > 0 else ())
    scale_problem = _Problem(base, batch, dt, ns, noise_k, prior_sigma, scale_names)
    ident = _identifiability(problem, x, scale_problem)
    resid = problem.residuals(x)[: batch.n_points] * noise_k
    train_rmse = float(1e3 * np.sqrt(np.mean(resid**2)))
    val = free_run_rmse_mk(est, runs, holdout, dt, ns)
    est = replace(est, noise_k=float(np.clip(np.std(resid), 1e-4, 0.05)))
    truth = _truth_params(log)
    errs = param_errors(est, truth) if truth is not None else None
    at_bound = [n for n, v, a, b in zip(names, x, lo, hi, strict=True)
                if v <= a + 1e-6 or v >= b - 1e-6]
    fit = {
        "method": "output-error least squares (scipy trf, soft_l1, f_scale 3 sigma), batched "
                  "finite-difference Jacobian",
        "initial_state": "Tc = first measured Tc; Tm, Th of the steady state holding it "
                         "(holding current within HOLD_BRACKET_A, else at rest with I = 0) "
                         "under the candidate parameters",
        "prior": prior if isinstance(prior, str) else "custom",
        "substeps": ns, "integration_dt_s": dt / ns,
        "segments": [[s.run, s.length] for s in segments], "holdout_runs": holdout,
        "n_samples_used": used, "n_samples_total": total,
        "train_rmse_mk": train_rmse, "validation_rmse_truth_mk": val.get("truth"),
        "nfev": int(sol.nfev), "status": int(sol.status), "message": str(sol.message),
        "n_simulations": problem.n_sims, "fit_time_s": t_fit,
        "total_time_s": time.perf_counter() - t_start, "at_bounds": at_bound,
        "x": {n: float(v) for n, v in zip(names, x, strict=True)},
    }
    return GreyBoxResult(params=est, validation_rmse_mk=val["measured"],
                         fraction_used=used / total, identifiability=ident, param_errors=errs,
                         fit=fit)
