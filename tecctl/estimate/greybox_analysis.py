"""The grey-box fit's parametrisation, and what is learnt about it: identifiability (singular
values, standard errors, unidentifiable and weak directions) and, on simulated logs, the errors
against the true module. The reasoning is in :mod:`tecctl.estimate.greybox`."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from tecctl.estimate.segments import Batch
from tecctl.log.loader import SweepLog
from tecctl.plant.params import PlantParams, module_params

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
WEAK_SE = 0.05  # standard error (log units, ~relative) above this: weakly identified
AMBIENT_PRIOR_K = 0.5  # prior width of the ambient offset (K)


class Sensitivities(Protocol):
    """What :func:`identifiability` needs of a fit problem (:class:`~tecctl.estimate.greybox.
    GreyBoxProblem`)."""

    names: tuple[str, ...]
    prior_sigma: float
    batch: Batch

    def jacobian(self, x: np.ndarray, h: float = 1e-5, central: bool = False) -> np.ndarray: ...


def identifiability(problem: Sensitivities, x: np.ndarray, scale_problem: Sensitivities
                    ) -> dict[str, Any]:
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


def truth_params(log: SweepLog) -> PlantParams | None:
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
