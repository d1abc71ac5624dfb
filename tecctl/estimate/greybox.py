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
  hidden nodes at rest (I = 0) around a pinned cold side. Such a run (the log says so per run,
  ``SweepLog.run_starts``) starts with ``Tc`` = the first
  measured ``Tc`` and ``Tm``, ``Th`` of that settled state *under the candidate parameters*
  (:func:`tecctl.plant.states.start_hidden`, a batched Newton solve of the three balances for
  (I, Tm, Th) with ``Tc`` pinned). A board's run starts where the run before left the module:
  its free run is warmed up over the runs before it (:mod:`tecctl.estimate.segments`), so its
  hidden nodes start where the candidate model says they were. No per-run initial states are
  estimated. (Assuming rest everywhere instead costs ~80 mK of free-run validation error on the
  paper preset's calibration sweep: runs start up to 15 K from ambient; assuming a board's runs
  settled cost 16–20 mK of the true plant's own free run in tests/test_run_start_state.py.)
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
:mod:`tecctl.estimate.greybox_analysis`, the result, the problem and the validation verdict in
:mod:`tecctl.estimate.greybox_model`, the structure and multi-start search in
:mod:`tecctl.estimate.search`; here :func:`identify`, the entry point, and the names callers
import from this module.
"""

from __future__ import annotations

from tecctl.estimate.greybox_analysis import (
    ALL_PARAMS,
    FIXED_BY_FAMILY,
    LIN_PARAMS,
    LOG_PARAMS,
    SCALE_PARAM,
    UNIDENTIFIABLE_REL,
    WEAK_SE,
    param_errors,
)
from tecctl.estimate.greybox_model import (
    LAG_PARAM,
    VALIDATION_LIMIT_RATIO,
    GreyBoxProblem,
    GreyBoxResult,
    Progress,
    free_run_rmse_mk,
    sensor_noise_k,
    validation_verdict,
)
from tecctl.estimate.segments import Batch, Segment, make_batch, select_segments
from tecctl.log.loader import SweepLog
from tecctl.plant.freerun import choose_substeps, simulate_batch
from tecctl.plant.params import PlantParams, get_preset
from tecctl.plant.states import HOLD_BRACKET_A, start_hidden

# Re-exported: callers (tests, benchmarks, fit reports) import these from here.
__all__ = ["ALL_PARAMS", "FIXED_BY_FAMILY", "HOLD_BRACKET_A", "LAG_PARAM", "LIN_PARAMS",
           "LOG_PARAMS", "SCALE_PARAM", "UNIDENTIFIABLE_REL", "VALIDATION_LIMIT_RATIO", "WEAK_SE",
           "Batch", "GreyBoxProblem", "GreyBoxResult", "Segment", "choose_substeps",
           "free_run_rmse_mk", "identify", "make_batch", "param_errors", "select_segments",
           "sensor_noise_k", "simulate_batch", "validation_verdict"]
# old private names, kept for existing imports
_make_batch = make_batch
_settled_hidden = start_hidden


def identify(log: SweepLog, budget: float | None = None, seed: int = 0,
             holdout_fraction: float = 0.2, prior: PlantParams | str | None = None,
             noise_k: float = 0.002, prior_sigma: float = 1.0, max_nfev: int = 40,
             substeps: int | None = None, progress: Progress | None = None,
             quick: bool = False, budget_s: float | None = None) -> GreyBoxResult:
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
    :param budget_s: fit on the training runs' samples within this many seconds of the sweep's
        start (a time budget, ``tecctl fit --budget 120s``; ``budget`` must then be None).
    """
    from tecctl.estimate.search import search

    extra = None if prior is None else (get_preset(prior) if isinstance(prior, str) else prior)
    return search(log, budget=budget, seed=seed, holdout_fraction=holdout_fraction,
                  extra_start=extra, noise_k=noise_k, prior_sigma=prior_sigma,
                  max_nfev=max_nfev, substeps=substeps, progress=progress, quick=quick,
                  budget_s=budget_s)
