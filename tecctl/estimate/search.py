"""Structure and multi-start search of the grey-box identification, with a data-driven fallback.

Nothing here reads a simulator preset name: a log from tecctl's simulator, a foreign family, a
third-party driver or a board is identified the same way.

1. **Candidates.** Every structure of the library — the cold Peltier junction on the measured
   node or on a middle node ("c"/"m"), a stray hot -> cold conduction path fitted or absent, the
   measurement read directly or through a first-order sensor lag (a 4th state) — from each start
   of the library: the ``butterfly`` and ``paper`` sets and plant.md's heavier package (as
   *starts*, their junction and stray path replaced by the structure's; the lagged structures
   from the datasheet start only). Every physical parameter
   (the Seebeck coefficient aside, fixed at the datasheet value to remove the exact scale
   symmetry, see :mod:`tecctl.estimate.greybox`) is fitted in log space within a wide physical
   range (:data:`PHYSICAL_RANGES`), not around one preset.
2. **Screening, then refinement.** Each candidate gets a short fit (``screen_nfev``); all are
   ranked by their held-out free-run RMSE (whole runs never fitted on); the best two are refined
   to ``max_nfev``, with one more start perturbed from the best (seeded). Beside them, the
   single-topology fit this search replaced (:func:`fit_narrow`: each datasheet set with its own
   junction, ±log 3, a tighter prior) is a candidate too, so that the search never does worse
   than it on the library's own packages (9 s of data do not pin the wide ranges down). The
   best held-out error of the refined and narrow fits wins.
3. **Verdict.** ``ok`` iff that error is within 3x the sensor noise estimated from the data
   (:func:`tecctl.estimate.greybox.validation_verdict`).
4. **Fallback.** Where no physical structure validates, a continuous-time LTI model in modal form
   (:class:`tecctl.plant.statemodel.LtiModel`, 3 and 4 states, started from the best physical
   candidates linearised) is fitted by the same output error and validated the same way; it
   serves when it validates, or when nothing does and it is the better of the two (then not ok).

Every candidate's train / held-out error is in ``fit["search"]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from tecctl.estimate.greybox_analysis import (
    ALL_PARAMS,
    FIXED_BY_FAMILY,
    LOG_PARAMS,
    identifiability,
    param_errors,
    truth_params,
)
from tecctl.estimate.greybox_model import (
    LAG_PARAM,
    LIN_PARAMS,
    VERBOSE,
    GreyBoxProblem,
    GreyBoxResult,
    Progress,
    sensor_noise_k,
    validation_verdict,
)
from tecctl.estimate.segments import Batch, Segment, make_batch, select_segments
from tecctl.log.loader import SweepLog
from tecctl.plant.freerun import choose_substeps, simulate_batch
from tecctl.plant.params import BUTTERFLY, PAPER, PlantParams
from tecctl.plant.statemodel import (
    LaggedSensorModel,
    LtiModel,
    StateModel,
    ThreeNodeModel,
    lti_from_plant,
    simulate_lagged,
    simulate_lti,
)

#: physical ranges (bounds of the fit) of the fitted parameters, wide around plant.md's packages:
#: from a small butterfly cold side to a heavy mount, TEC and strays from negligible to dominant
PHYSICAL_RANGES: dict[str, tuple[float, float]] = {
    "c_c": (0.003, 3.0), "c_m": (0.003, 5.0), "c_h": (0.1, 60.0),
    "g_cm": (0.005, 10.0), "g_mh": (0.002, 20.0), "g_ch": (1e-5, 0.2), "g_ha": (0.02, 10.0),
    "g_ca": (1e-5, 0.5), "r_ref": (0.3, 3.0), "q_laser": (0.005, 1.5), LAG_PARAM: (0.01, 3.0),
}
AMBIENT_RANGE_K = 5.0  # the ambient offset, additive (K)
STRAY_OFF_W_PER_K = 1e-6  # g_ch of a structure without the stray path (fixed)
G_CA_START = 1e-3  # a start whose g_ca is zero starts here (log space)
LAG_START_S = 0.2
#: the single-topology fit the search replaced, kept as candidates so the search is never worse
#: than it on the library's own packages: each datasheet set with its junction and g_ca, every
#: parameter within ±log 3 of it, a prior of this width (log units)
NARROW_STARTS = ("butterfly", "paper")
NARROW_BOUND_LOG = math.log(3.0)
NARROW_PRIOR_SIGMA = 0.5

#: the library's starts: datasheet sets, each only a starting point
STARTS: dict[str, PlantParams] = {
    "butterfly": BUTTERFLY,
    "paper": PAPER,
    "heavy": replace(BUTTERFLY, c_c=0.4, c_m=0.1, c_h=3.0, g_cm=0.3, g_ha=0.6),
}
PHYSICAL_NAMES = ("c_c", "c_m", "c_h", "g_cm", "g_mh", "g_ch", "g_ha", "g_ca", "r_ref", "q_laser")


@dataclass(frozen=True)
class Structure:
    """One physical structure of the library."""

    junction: str  # "c" or "m"
    stray: bool  # the g_ch path fitted (else fixed at STRAY_OFF_W_PER_K)
    lag: bool  # a first-order sensor lag state in front of the cold node

    @property
    def name(self) -> str:
        return (f"threenode-junction-{self.junction}{'-stray' if self.stray else ''}"
                f"{'-lag' if self.lag else ''}")

    @property
    def serving_name(self) -> str:
        """The structure name a consumer sees (the stray path is a parameter value there)."""
        return f"threenode-junction-{self.junction}{'-lag' if self.lag else ''}"


STRUCTURES = tuple(Structure(j, s, g) for j in ("c", "m") for s in (True, False)
                   for g in (False, True))


@dataclass
class Data:
    """What every candidate is fitted on and validated against."""

    runs: list[dict[str, np.ndarray]]
    batch: Batch  # training segments
    holdout: list[int]
    val_batch: Batch | None  # held-out runs, whole
    dt: float
    noise_k: float  # residual scale
    segments: list[Segment]


@dataclass
class Candidate:
    """A fitted candidate: the model, how it was fitted, its errors."""

    label: str
    structure: str
    start: str
    model: StateModel
    x: np.ndarray
    train_rmse_mk: float
    validation_rmse_mk: float
    validation_truth_mk: float | None
    nfev: int
    stage: str
    problem: Any = None
    at_bounds: tuple[str, ...] = ()
    message: str = ""

    def row(self) -> dict[str, Any]:
        return {"candidate": self.label, "structure": self.structure, "start": self.start,
                "stage": self.stage, "train_rmse_mk": self.train_rmse_mk,
                "validation_rmse_mk": self.validation_rmse_mk, "nfev": self.nfev,
                "at_bounds": list(self.at_bounds)}


def _start_params(start: PlantParams, st: Structure) -> PlantParams:
    g_ch = max(start.g_ch, 0.005) if st.stray else STRAY_OFF_W_PER_K
    p = replace(start, junction=st.junction, g_ch=g_ch, g_ca=start.g_ca or G_CA_START)  # type: ignore[arg-type]
    # inside the ranges, so that the bounds below straddle zero
    kw: dict[str, Any] = {n: float(np.clip(getattr(p, n), *PHYSICAL_RANGES[n]))
                          for n in PHYSICAL_NAMES}
    return replace(p, **kw)


def _names(st: Structure) -> tuple[str, ...]:
    phys = tuple(n for n in PHYSICAL_NAMES if st.stray or n != "g_ch")
    return (*phys, *((LAG_PARAM,) if st.lag else ()), *LIN_PARAMS)


def _bounds(base: PlantParams, names: tuple[str, ...], lag0: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for n in names:
        if n in LIN_PARAMS:
            lo.append(-AMBIENT_RANGE_K)
            hi.append(AMBIENT_RANGE_K)
            continue
        v = lag0 if n == LAG_PARAM else getattr(base, n)
        a, b = PHYSICAL_RANGES[n]
        lo.append(math.log(a / v))
        hi.append(math.log(b / v))
    return np.array(lo), np.array(hi)


def _rmse_mk(sim: np.ndarray, batch: Batch, truth: bool = False) -> float:
    ref = batch.truth if truth else batch.meas
    if ref is None:
        return float("nan")
    m = batch.mask
    err = sim[m] - ref[m]
    val = float(1e3 * np.sqrt(np.mean(err**2)))
    return val if math.isfinite(val) else float("inf")


def simulate_model(model: StateModel, batch: Batch, dt: float) -> np.ndarray:
    """Free run of a served model over a batch: (n_steps, n_runs)."""
    if isinstance(model, LtiModel):
        lam, b0, b1, b2 = (np.asarray(v)[:, None] for v in (model.lam, model.b0, model.b1,
                                                            model.b2))
        with np.errstate(all="ignore"):
            return simulate_lti(lam, b0, b1, b2, batch.tc0, batch.current, dt)
    p = model.params if isinstance(model, (ThreeNodeModel, LaggedSensorModel)) else None
    assert p is not None
    ns = _substeps(p, dt)
    with np.errstate(all="ignore"):
        if isinstance(model, LaggedSensorModel):
            return simulate_lagged(p, model.lag_s, batch.tc0, batch.current, dt, ns)
        return simulate_batch(p, batch.tc0, batch.current, dt, ns)


def _substeps(p: PlantParams, dt: float) -> int:
    try:
        return min(64, choose_substeps(p, dt))
    except (RuntimeError, np.linalg.LinAlgError, ValueError):
        return max(1, math.ceil(dt / 0.01))


def _validate(model: StateModel, data: Data) -> tuple[float, float | None]:
    """(free-run RMSE over the whole held-out runs, the same against the true Tc) in mK."""
    batch = data.val_batch
    if batch is None:
        return float("nan"), None
    sim = simulate_model(model, batch, data.dt)
    truth = _rmse_mk(sim, batch, truth=True) if batch.truth is not None else None
    return _rmse_mk(sim, batch), truth


def fit_physical(data: Data, st: Structure, start_name: str, start: PlantParams, nfev: int,
                 prior_sigma: float, stage: str, x0: np.ndarray | None = None) -> Candidate:
    """One bounded output-error fit of structure ``st`` from ``start`` (``x0`` in its log-ratio
    coordinates, default the start itself)."""
    base = _start_params(start, st)
    names = _names(st)
    ns = _substeps(base, data.dt)
    problem = GreyBoxProblem(base, data.batch, data.dt, ns, data.noise_k, prior_sigma, names,
                             lag0=LAG_START_S)
    lo, hi = _bounds(base, names, LAG_START_S)
    x_init = np.clip(problem.x0 if x0 is None else x0, lo + 1e-9, hi - 1e-9)
    with np.errstate(all="ignore"):
        sol = least_squares(problem.residuals, x_init, jac=problem.jacobian, bounds=(lo, hi),
                            method="trf", loss="soft_l1", f_scale=3.0, x_scale="jac",
                            max_nfev=nfev, xtol=1e-6, ftol=1e-5, verbose=VERBOSE)
        resid = problem.residuals(sol.x)[: data.batch.n_points] * data.noise_k
    est = replace(problem.params_of(sol.x), noise_k=float(np.clip(np.std(resid), 1e-4, 0.05)))
    model: StateModel = (LaggedSensorModel(est, float(problem.lag_of(sol.x))) if st.lag
                         else ThreeNodeModel(est))
    val, val_truth = _validate(model, data)
    at_bounds = tuple(n for n, v, a, b in zip(names, sol.x, lo, hi, strict=True)
                      if v <= a + 1e-6 or v >= b - 1e-6)
    return Candidate(label=f"{st.name}/{start_name}", structure=st.serving_name,
                     start=start_name, model=model, x=sol.x,
                     train_rmse_mk=float(1e3 * np.sqrt(np.mean(resid**2))),
                     validation_rmse_mk=val, validation_truth_mk=val_truth, nfev=int(sol.nfev),
                     stage=stage, problem=problem, at_bounds=at_bounds, message=str(sol.message))


def fit_narrow(data: Data, start_name: str, start: PlantParams, nfev: int,
               stage: str = "narrow") -> Candidate:
    """The single-topology fit the search replaced: ``start``'s own junction, stray path and
    g_ca, every parameter of :data:`LOG_PARAMS` within ±log 3 of it (the ambient ±5 K), a prior
    of :data:`NARROW_PRIOR_SIGMA` toward it."""
    names = (*LOG_PARAMS, *LIN_PARAMS)
    ns = _substeps(start, data.dt)
    problem = GreyBoxProblem(start, data.batch, data.dt, ns, data.noise_k, NARROW_PRIOR_SIGMA,
                             names)
    lo = np.array([-NARROW_BOUND_LOG] * len(LOG_PARAMS) + [-AMBIENT_RANGE_K] * len(LIN_PARAMS))
    hi = -lo
    with np.errstate(all="ignore"):
        sol = least_squares(problem.residuals, problem.x0, jac=problem.jacobian, bounds=(lo, hi),
                            method="trf", loss="soft_l1", f_scale=3.0, x_scale="jac",
                            max_nfev=nfev, xtol=1e-6, ftol=1e-5, verbose=VERBOSE)
        resid = problem.residuals(sol.x)[: data.batch.n_points] * data.noise_k
    est = replace(problem.params_of(sol.x), noise_k=float(np.clip(np.std(resid), 1e-4, 0.05)))
    model = ThreeNodeModel(est)
    val, val_truth = _validate(model, data)
    at_bounds = tuple(n for n, v, a, b in zip(names, sol.x, lo, hi, strict=True)
                      if v <= a + 1e-6 or v >= b - 1e-6)
    return Candidate(label=f"narrow-junction-{start.junction}/{start_name}",
                     structure=model.structure, start=start_name, model=model, x=sol.x,
                     train_rmse_mk=float(1e3 * np.sqrt(np.mean(resid**2))),
                     validation_rmse_mk=val, validation_truth_mk=val_truth, nfev=int(sol.nfev),
                     stage=stage, problem=problem, at_bounds=at_bounds, message=str(sol.message))


class LtiProblem:
    """Output-error residuals of an :class:`LtiModel` with a batched forward-difference Jacobian;
    ``x`` = (log lam (n), b0 (n), b1 (n), b2 (n))."""

    def __init__(self, n: int, batch: Batch, dt: float, noise_k: float) -> None:
        self.n, self.batch, self.dt, self.noise = n, batch, dt, noise_k

    def split(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        n = self.n
        return np.exp(x[:n]), x[n:2 * n], x[2 * n:3 * n], x[3 * n:]

    def _sim(self, xs: np.ndarray) -> np.ndarray:
        """xs (4n, n_batch) -> (n_steps, n_batch, n_runs)."""
        lam, b0, b1, b2 = (v[:, :, None] for v in self.split(xs))
        with np.errstate(all="ignore"):
            sim = simulate_lti(lam, b0, b1, b2, self.batch.tc0, self.batch.current, self.dt)
        return np.nan_to_num(np.clip(sim, -1e3, 1e3), nan=1e3)

    def _resid(self, sim: np.ndarray) -> np.ndarray:
        m = self.batch.mask
        return ((sim - self.batch.meas[:, None, :]) / self.noise).transpose(0, 2, 1)[m]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self._resid(self._sim(x[:, None]))[:, 0]

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        h = 1e-6 * np.maximum(1.0, np.abs(x))
        xs = np.concatenate([x[:, None], x[:, None] + np.diag(h)], axis=1)
        r = self._resid(self._sim(xs))
        return (r[:, 1:] - r[:, :1]) / h

    def model(self, x: np.ndarray, noise_k: float) -> LtiModel:
        lam, b0, b1, b2 = self.split(x)
        return LtiModel(lam=tuple(map(float, lam)), b0=tuple(map(float, b0)),
                        b1=tuple(map(float, b1)), b2=tuple(map(float, b2)), noise_k=noise_k)


def fit_lti(data: Data, start: LtiModel, start_name: str, nfev: int) -> Candidate:
    """Output-error fit of an LTI model of ``start``'s order from ``start``; poles within
    1/(0.005 s) .. 1/(300 s)."""
    n = start.n_states
    problem = LtiProblem(n, data.batch, data.dt, data.noise_k)
    x0 = np.concatenate([np.log(start.lam), start.b0, start.b1, start.b2])
    lo = np.concatenate([np.full(n, math.log(1 / 300.0)), np.full(3 * n, -np.inf)])
    hi = np.concatenate([np.full(n, math.log(1 / 0.005)), np.full(3 * n, np.inf)])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    sol = least_squares(problem.residuals, x0, jac=problem.jacobian, bounds=(lo, hi),
                        method="trf", loss="soft_l1", f_scale=3.0, x_scale="jac",
                        max_nfev=nfev, xtol=1e-8, ftol=1e-6, verbose=VERBOSE)
    resid = problem.residuals(sol.x) * data.noise_k
    model = problem.model(sol.x, float(np.clip(np.std(resid), 1e-4, 0.05)))
    val, val_truth = _validate(model, data)
    return Candidate(label=f"{model.structure}/{start_name}", structure=model.structure,
                     start=start_name, model=model, x=sol.x,
                     train_rmse_mk=float(1e3 * np.sqrt(np.mean(resid**2))),
                     validation_rmse_mk=val, validation_truth_mk=val_truth, nfev=int(sol.nfev),
                     stage="fallback", message=str(sol.message))


def _key(c: Candidate) -> tuple[float, float]:
    """Rank by held-out free-run error; ties (no held-out run: every one NaN) by training error."""
    v, t = c.validation_rmse_mk, c.train_rmse_mk
    return (v if math.isfinite(v) else float("inf"), t if math.isfinite(t) else float("inf"))


def search(log: SweepLog, budget: float | None = None, seed: int = 0,
           holdout_fraction: float = 0.2, extra_start: PlantParams | None = None,
           noise_k: float = 0.002, prior_sigma: float = 1.0, max_nfev: int = 40,
           substeps: int | None = None, screen_nfev: int = 4, n_refine: int = 2,
           progress: Progress | None = None, quick: bool = False,
           budget_s: float | None = None) -> GreyBoxResult:
    """The structure and multi-start search (module docstring). ``substeps`` is accepted for
    the old signature and ignored: each candidate chooses its own from its time constants.

    ``quick``: the narrow candidates only (then the fallback where they do not validate), no
    structure screening: for the test suite's many fits on the library's own presets
    (``TECCTL_GREYBOX_SEARCH=quick``, :func:`tecctl.fitting.identify_greybox`), never the
    default; the verdict is the same rule."""
    t_start = time.perf_counter()

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, float(min(1.0, max(0.0, frac))))

    dt = log.period
    runs, run_starts = log.runs(), log.run_starts()
    segments, holdout = select_segments(runs, budget, seed, holdout_fraction, period=dt,
                                        budget_s=budget_s)
    val_batch = (make_batch(runs, [Segment(k, len(runs[k]["t_s"])) for k in holdout], run_starts)
                 if holdout else None)
    data = Data(runs=runs, batch=make_batch(runs, segments, run_starts), holdout=holdout, val_batch=val_batch,
                dt=dt, noise_k=noise_k, segments=segments)
    timing: dict[str, float] = {}
    t_stage = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal t_stage
        now = time.perf_counter()
        timing[stage] = round(now - t_stage, 3)
        t_stage = now

    # the single-topology fit the search replaced, from each datasheet set: the search never
    # ranks below it
    narrow = [fit_narrow(data, name, STARTS[name], max_nfev) for name in NARROW_STARTS]
    lap("narrow")
    starts = dict(STARTS)
    if extra_start is not None:
        starts["given"] = extra_start
    # a sensor lag is a refinement of a structure: screened from the datasheet start only
    jobs = [] if quick else [(st, name, p) for st in STRUCTURES for name, p in starts.items()
                             if not st.lag or name == "butterfly"]
    screened: list[Candidate] = []
    for k, (st, name, p) in enumerate(jobs):
        report("screen", k / len(jobs))
        screened.append(fit_physical(data, st, name, p, screen_nfev, prior_sigma, "screen"))
    # ranked on the whole held-out runs, as the refined candidates are
    screened.sort(key=_key)
    lap("screen")
    # refine the best n_refine candidates and one perturbed from the best (seeded)
    refined: list[Candidate] = []
    rng = np.random.default_rng(seed)
    plan = [(c, c.x) for c in screened[:n_refine]]
    if screened:
        best = screened[0]
        plan.append((best, best.x + rng.normal(0.0, 0.3, size=best.x.shape)))
    by_label = {f"{st.name}/{name}": (st, p) for st, name, p in jobs}
    for k, (c, x0) in enumerate(plan):
        report("refine", k / len(plan))
        st, p = by_label[c.label]
        r = fit_physical(data, st, c.start, p, max_nfev, prior_sigma,
                         "refine" if k < n_refine else "refine-perturbed", x0=x0)
        refined.append(r)
    lap("refine")
    # every candidate was validated on the whole held-out runs; a refined or a narrow one wins
    # (a screened one is a refined one's start)
    final = sorted(refined + narrow, key=_key)
    best_phys = final[0]
    physical = final + screened
    noise_data = sensor_noise_k(runs)
    verdict = validation_verdict(best_phys.validation_rmse_mk, noise_data)
    fallback: list[Candidate] = []
    serving = best_phys
    if not verdict["ok"]:
        report("fallback", 0.0)
        lti_starts: list[tuple[str, LtiModel]] = []
        seen: set[int] = set()
        for c in physical:
            lin = lti_from_plant(c.model) if c.model.n_states not in seen else None
            if lin is not None:
                seen.add(c.model.n_states)
                lti_starts.append((c.label, lin))
            if len(seen) == 2:
                break
        for k, (name, lin) in enumerate(lti_starts):
            report("fallback", k / max(1, len(lti_starts)))
            try:
                fallback.append(fit_lti(data, lin, name, max(2 * max_nfev, 60)))
            except (ValueError, np.linalg.LinAlgError):
                continue
        fallback.sort(key=_key)
        lap("fallback")
        if fallback and _key(fallback[0]) < _key(best_phys):
            serving = fallback[0]
            verdict = validation_verdict(serving.validation_rmse_mk, noise_data)
    report("analysis", 0.0)
    result = _result(log, data, best_phys, serving, physical, fallback, verdict, budget,
                     prior_sigma, t_start)
    lap("analysis")
    result.fit["stage_time_s"] = timing
    report("done", 1.0)
    return result


def _result(log: SweepLog, data: Data, best: Candidate, serving: Candidate,
            physical: list[Candidate], fallback: list[Candidate], verdict: dict[str, Any],
            budget: float | None, prior_sigma: float, t_start: float) -> GreyBoxResult:
    problem = best.problem
    assert isinstance(problem, GreyBoxProblem)
    est = best.model.params if isinstance(best.model, (ThreeNodeModel, LaggedSensorModel)) else None
    assert est is not None
    names = problem.names
    # g_ca only where the candidate has that path (a zero g_ca has no log-space direction)
    scale_names = tuple(n for n in (*ALL_PARAMS, "g_ca", *((LAG_PARAM,) if LAG_PARAM in names
                                                           else ()))
                        if (n != "g_ch" or "g_ch" in names)
                        and (n != "g_ca" or problem.prior.g_ca > 0))
    scale_problem = GreyBoxProblem(problem.prior, data.batch, data.dt, problem.substeps,
                                   data.noise_k, prior_sigma, scale_names, lag0=problem.lag0)
    with np.errstate(all="ignore"):
        ident = identifiability(problem, best.x, scale_problem)
    ident["fixed"] = {k: v for k, v in ident["fixed"].items() if k not in ("junction", "g_ca")}
    ident["fixed"]["junction"] = "chosen by the structure search (fit['search'])"
    truth = truth_params(log)
    errs = param_errors(est, truth) if truth is not None else None
    total = log.n_samples
    used = sum(s.length for s in data.segments)
    rows = [c.row() for c in physical] + [c.row() for c in fallback]
    if not verdict["ok"] and math.isfinite(serving.validation_rmse_mk):
        verdict = {**verdict, "reason": f"{verdict['reason']}: no structure searched "
                   f"({len(rows)} candidates, best {serving.label}) validates"}
    fit = {
        "method": "structure and multi-start search of output-error least squares (scipy trf, "
                  "soft_l1, f_scale 3 sigma) over physical ranges; ranked by held-out free run",
        "initial_state": "Tc = first measured Tc; hidden states of the steady state holding it "
                         "under the candidate model",
        "structure": serving.structure, "serving": serving.label,
        "best_physical": best.label, "prior": best.start,
        "search": rows,
        "substeps": problem.substeps, "integration_dt_s": data.dt / problem.substeps,
        "segments": [[s.run, s.length] for s in data.segments], "holdout_runs": data.holdout,
        "n_samples_used": used, "n_samples_total": total, "budget": budget,
        "train_rmse_mk": serving.train_rmse_mk,
        "validation_rmse_truth_mk": serving.validation_truth_mk,
        "best_physical_validation_rmse_mk": best.validation_rmse_mk,
        "nfev": best.nfev, "message": best.message,
        "total_time_s": time.perf_counter() - t_start, "at_bounds": list(best.at_bounds),
        "x": {n: float(v) for n, v in zip(names, best.x, strict=True)},
        # what ``x`` is relative to: the best physical candidate's problem can be rebuilt
        "start_params": problem.prior.to_dict(), "prior_sigma": problem.prior_sigma,
        "lag0_s": problem.lag0,
        "fixed": [*FIXED_BY_FAMILY[2:], "alpha_ref"],
    }
    return GreyBoxResult(params=est, validation_rmse_mk=serving.validation_rmse_mk,
                         fraction_used=used / total, identifiability=ident, param_errors=errs,
                         fit=fit, validation=verdict, model=serving.model.to_dict())
