"""MPC: the box-QP solver and a short closed loop on the oracle model."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from tecctl.control.loop import run_closed_loop
from tecctl.control.mpc import MpcController, solve_box_qp
from tecctl.control.scenarios import Scenario
from tecctl.plant.params import module_params
from tecctl_drivers.sim import SimDriver


def test_box_qp_matches_reference() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        a = rng.standard_normal((8, 8))
        h = a @ a.T + 0.1 * np.eye(8)
        g = 5 * rng.standard_normal(8)
        x, _ = solve_box_qp(h, g, -1.5, 1.5, np.zeros(8))
        ref = minimize(lambda v, h=h, g=g: 0.5 * v @ h @ v + g @ v, np.zeros(8),
                       jac=lambda v, h=h, g=g: h @ v + g,
                       bounds=[(-1.5, 1.5)] * 8, method="L-BFGS-B", options={"gtol": 1e-12})
        assert np.all(np.abs(x) <= 1.5 + 1e-12)
        assert 0.5 * x @ h @ x + g @ x <= ref.fun + 1e-7


def test_mpc_oracle_step_respects_limit_and_settles() -> None:
    p = module_params("butterfly", "SN0001")
    scen = Scenario("s", "", 5.0, 25.0, [(0.0, 25.0), (0.5, 27.0)])
    with SimDriver(preset="butterfly", module="SN0001") as drv:
        out = run_closed_loop(drv, MpcController(p, "mpc-oracle"), scen)
    assert np.abs(out.current).max() <= 1.5
    assert out.metrics["settling_s"] < 1.0


def test_adaptive_estimator_makes_mpc_robust_to_module_spread() -> None:
    """The model of SN0001 on module SN0002 (±10 % spread): the innovation-adaptive filter lets
    the MPC settle the 2 K step in a fraction of the time the same MPC with a fixed process
    noise needs (measured 0.17 s vs 0.69 s), with a small overshoot."""
    p = module_params("paper", "SN0001")
    scen = Scenario("s", "", 4.0, 25.0, [(0.0, 25.0), (0.5, 27.0)])
    out = {}
    for label, kw in (("adaptive", {}), ("fixed", {"q_boost": 1.0, "q_dist_w": 3e-3})):
        with SimDriver(preset="paper", module="SN0002") as drv:
            out[label] = run_closed_loop(drv, MpcController(p, "mpc", **kw), scen).metrics
    assert out["adaptive"]["settling_s"] < 0.3
    assert out["adaptive"]["settling_s"] < 0.5 * out["fixed"]["settling_s"]
    assert out["adaptive"]["overshoot_mk"] < 20.0 < out["fixed"]["overshoot_mk"]


def test_mpc_plans_around_a_current_added_after_it() -> None:
    """A +0.4 A pulse added to the board's current after the controller: the MPC sees it in the
    readback (readback minus command) and cancels it from the next period, so T_c is back in
    the ±10 mK band during the pulse instead of sitting off by the pulse's first-period kick."""
    from tecctl.control.scenarios import Disturbance

    p = module_params("paper", "SN0001")
    scen = Scenario("pulse", "", 3.0, 25.0, [(0.0, 25.0)],
                    [Disturbance("current", 1.0, 1.5, 0.4)])
    with SimDriver(preset="paper", module="SN0001") as drv:
        out = run_closed_loop(drv, MpcController(p, "mpc-oracle"), scen)
    e = 1e3 * (out.tc_true - out.setpoint)
    late = (out.t > 1.6) & (out.t < 2.5)  # the second half of the pulse
    assert np.abs(e[late]).max() < 10.0
    assert out.metrics["peak_dev_mk"] < 35.0
    # the commands stay within the limit even though the board's current is offset
    assert np.abs(out.current[late] - 0.4).max() <= 1.5 + 1e-9
