"""The MPC's check on its own model before ``auto`` lets it drive a module.

A validated model predicts the module's free run within 3x the sensor noise; what it also
predicts well is what the MPC *does* with it (measured: 101 mK of overshoot on the model against
98 mK on the true `butterfly` module, 5 mK against 9 mK on `paper`). So before ``auto`` picks
``mpc`` it runs the MPC on a simulator of the validated three-node model through the gain
search's setpoint pattern (:func:`~tecctl.control.gainsearch.pattern_scenario`: heating and
cooling, saturated and linear steps) and scores it as a tuning check is scored
(:func:`~tecctl.control.verify.score_try`); an MPC that overshoots or does not settle there is
not used, and ``auto`` says why. No board time: the run is on the model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tecctl.control.base import Controller
from tecctl.control.metrics import BAND_K

#: the check's limits: overshoot with margin under the 20 mK goal, settling within the hold
TWIN_HOLD_S = 5.0
TWIN_MAX_OVERSHOOT_K = 0.010
TWIN_SETPOINT_C = 25.0


def mpc_twin_check(resources: Any, build: Callable[[], Controller]) -> dict[str, Any]:
    """Run the controller ``build()`` makes (the MPC of ``resources``) on a simulator of the
    identified model; the verdict ``{"passed": bool, "failures": [...], "metrics": {...}}``,
    cached on ``resources``."""
    if resources.mpc_check is not None:
        return dict(resources.mpc_check)
    from tecctl.control.gainsearch import pattern_scenario
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.verify import score_try
    from tecctl.driver import Limits, get_driver_class

    scen = pattern_scenario(TWIN_SETPOINT_C, TWIN_HOLD_S, "mpc-twin-check")
    criteria = {"band_k": BAND_K, "max_overshoot_k": TWIN_MAX_OVERSHOOT_K,
                "max_settling_s": 0.5 * TWIN_HOLD_S, "osc_window_s": 2.0}
    ctrl = build()
    sim = get_driver_class("sim")(limits=Limits(current_a=1.5),
                                  preset=resources.greybox, seed=0)
    with sim:
        out = run_closed_loop(sim, ctrl, scen, dt=resources.dt)
    tc = out.tc_true if out.tc_true is not None else out.tc_meas
    metrics, failures = score_try(out.t, tc, scen, criteria)
    verdict = {"passed": not failures, "failures": failures,
               "metrics": {k: metrics[k] for k in ("settling_worst_s", "overshoot_each_mk",
                                                    "settling_each_s")}}
    resources.mpc_check = verdict
    return dict(verdict)
