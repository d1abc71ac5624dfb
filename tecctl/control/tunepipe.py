"""What ``tecctl tune`` does on an open driver, as one library call (the command, ``control -c
autotuned-pid`` without ``--gains`` and the benchmarks all run this): identify (relay/step
test, or a SOPDT from a sweep), derive gains by the rule, check them in closed loop on the same
driver detuning until they pass (:func:`~tecctl.control.verify.verify_gains`), then tecctl's
closed-loop 2-DOF gain search from them (:func:`~tecctl.control.gainsearch.search_gains`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tecctl.control.tuning import Fopdt, TuneResult

#: ``tecctl tune``'s search budget (trials on the driver)
DEFAULT_SEARCH_EVALS = 150


def tune_verified(drv: Any, method: str = "relay", rule: str = "amigo", setpoint: float = 25.0,
                  test_opts: dict[str, float] | None = None, model: Fopdt | None = None,
                  model_stats: dict[str, Any] | None = None, limit_a: float = 1.5,
                  check_step: float = 1.0, check_tries: int = 6, detune: float = 0.7,
                  search: bool = True, search_evals: int = DEFAULT_SEARCH_EVALS,
                  progress: Callable[[int, int, float], None] | None = None,
                  phase_progress: Callable[[str, float], None] | None = None,
                  dt: float | None = None) -> TuneResult:
    """Tune on the *open* ``drv``; the rule's verified gains, with ``searched`` set to the
    search's verified result (None when ``search`` is off or no candidate passed: then
    ``test["search"]`` says which). Raises VerificationFailed when the rule's gains fail every
    check (nothing to write). The test, the check and the search run at the period ``dt`` (s;
    None: :func:`~tecctl.control.autotune.driver_period`), recorded as ``period_s``.
    ``progress(done, total, best)``: the search's trials; ``phase_progress(phase, fraction)``:
    the test's and the check's phases."""
    from tecctl.control.autotune import autotune, driver_period, tuning_from_model
    from tecctl.control.gainsearch import search_gains
    from tecctl.control.verify import verify_gains

    period = driver_period(drv) if dt is None else dt
    if model is not None:
        res = tuning_from_model(model, "from-log", rule, period, float(limit_a),
                                {**(model_stats or {})})
    else:
        res = autotune(drv, method, rule, setpoint, dt=period, progress=phase_progress,
                       **(test_opts or {}))
    res.test["device"] = drv.describe()
    res = verify_gains(drv, res, setpoint, step_k=check_step, max_tries=check_tries,
                       detune_factor=detune, dt=period, progress=phase_progress)
    if search:
        res.searched = search_gains(drv, res, setpoint, max_evals=search_evals,
                                    progress=progress, dt=period)
        res.test["search"] = "passed" if res.searched is not None else "no candidate passed"
    else:
        res.test["search"] = "off"
    return res
