"""Bounds: the noise floor agrees with its analytic RMS; the segment grid."""

from __future__ import annotations

import pytest

from tecctl.control.bounds import Grid, noise_floor


def test_noise_floor_matches_analytic() -> None:
    nf = noise_floor(1.0, duration_s=300.0)
    assert nf["rms_mk"] == pytest.approx(nf["analytic_rms_mk"], rel=0.1)
    assert nf["stability_pp_mk"] > nf["rms_mk"]
    assert noise_floor(2.0, duration_s=100.0)["rms_mk"] > nf["rms_mk"]


def test_grid_covers_horizon() -> None:
    g = Grid.make(0.01, 2.0, 4.0, 30.0)
    assert g.edges[0] == 0 and g.n_steps == g.edges[-1]
    assert g.expand(g.edges[:-1].astype(float)).shape == (g.n_steps,)


def test_settling_bracket_is_ordered_and_tight_on_the_paper_preset() -> None:
    from tecctl.control.bounds import settling_bracket
    from tecctl.plant.params import module_params

    p = module_params("paper", "SN0001")
    b = settling_bracket(p, 25.0, 27.0, tail_s=10.0)
    assert 0.0 < b["lower_s"] <= b["upper_s"]
    # the cold node is driven directly on this preset: full power then dead-beat hold is optimal
    assert b["upper_s"] - b["lower_s"] <= 0.02
    assert b["held_error_mk"] < 10.0
    # cooling steps are slower than heating ones (Joule heat opposes the Peltier cooling)
    down = settling_bracket(p, 27.0, 24.0, tail_s=10.0)
    assert down["lower_s"] > b["lower_s"]


def test_error_energy_bracket_bounds_a_real_controller() -> None:
    """The certified lower bound on ∫e² holds for the best controller we have (mpc-oracle), and
    the bracket is ordered."""
    import numpy as np

    from tecctl.control.bounds import settling_bracket
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.mpc import MpcController, mpc_estimator
    from tecctl.control.scenarios import Scenario
    from tecctl.plant.params import module_params
    from tecctl_drivers.sim import SimDriver

    p = module_params("butterfly", "SN0001")
    b = settling_bracket(p, 25.0, 27.0, tail_s=5.0)
    assert 0.0 < b["sq_err_lower"] <= b["sq_err_upper"]
    scen = Scenario("s", "", 4.0, 25.0, [(0.0, 25.0), (0.5, 27.0)])
    with SimDriver(preset="butterfly", module="SN0001") as drv:
        out = run_closed_loop(drv, MpcController(p, mpc_estimator(p), "mpc-oracle"), scen)
    e = out.tc_true - out.setpoint
    energy = float(np.sum(e * e)) * 0.01
    # within 4 % of the bound: the MPC is close to the physical limit, and never below it
    assert b["sq_err_lower"] * (1 - 1e-3) <= energy <= 1.04 * b["sq_err_lower"]
