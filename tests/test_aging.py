"""Aging of simulated modules (tecctl.plant.aging): trajectories, where each acts, the driver's
fast-forward and a long hold's drift during a run.

The aged simulator is checked against a plant built directly from independently scaled
parameters (not against itself), and the foreign path against the network's own links.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tecctl.control.controllers import PidController
from tecctl.control.loop import run_closed_loop
from tecctl.control.plantcontrols import require_aging
from tecctl.control.scenarios import load_scenario, parse_scenario
from tecctl.errors import ConfigError
from tecctl.plant.aging import (
    HORIZON_H,
    PROFILES,
    Aging,
    Trajectory,
    age_network,
    age_params,
    get_aging,
    threshold_hours,
)
from tecctl.plant.foreign.families import family_network
from tecctl.plant.params import PAPER, module_params
from tecctl_drivers.sim import SimDriver


def test_trajectory_shapes_and_inverse() -> None:
    for shape in ("linear", "sqrt", "quadratic"):
        tr = Trajectory(-0.3, shape)  # type: ignore[arg-type]
        assert tr.factor(0.0) == 1.0
        assert tr.factor(HORIZON_H) == pytest.approx(0.7)
        assert tr.factor(3 * HORIZON_H) == pytest.approx(0.7)  # held beyond the horizon
        h = tr.hours_to(0.1)
        assert tr.factor(h) == pytest.approx(0.9)
    half = HORIZON_H / 2
    assert Trajectory(0.2, "sqrt").factor(half) == pytest.approx(1 + 0.2 * math.sqrt(0.5))
    assert Trajectory(0.2, "quadratic").factor(half) == pytest.approx(1.05)
    assert Trajectory(0.2).hours_to(0.3) == math.inf
    with pytest.raises(ValueError, match="shape"):
        Trajectory(0.1, "cubic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=">= 0"):
        Trajectory(0.1).factor(-1.0)


def test_profiles_and_threshold() -> None:
    assert get_aging("none") is None and get_aging(None) is None
    with pytest.raises(ValueError, match="unknown aging profile"):
        get_aging("rust")
    comb = PROFILES["combined"]
    f = comb.factors(HORIZON_H)
    assert f == pytest.approx({"contact": 0.7, "r": 1.2, "alpha": 0.95, "laser": 1.2})
    # the contact creep (sqrt) crosses 10 % first: at (0.1/0.3)^2 of the horizon
    assert threshold_hours(comb, 0.10) == pytest.approx(HORIZON_H / 9)


def test_age_params_touches_only_contacts_tec_and_load() -> None:
    aged = age_params(PAPER, PROFILES["combined"], HORIZON_H)
    changed = {k for k, v in PAPER.to_dict().items() if aged.to_dict()[k] != v}
    assert changed == {"g_cm", "g_mh", "g_ha", "r_ref", "alpha_ref", "q_laser"}
    assert aged.g_cm == pytest.approx(0.7 * PAPER.g_cm)
    assert aged.g_ch == PAPER.g_ch and aged.g_ca == PAPER.g_ca  # stray / gas paths
    assert age_params(PAPER, None, 1e6) is PAPER


def test_age_network_leaves_the_cold_sides_lid_paths() -> None:
    net = family_network("junction-ceramic")
    aged = age_network(net, PROFILES["contact-creep"], HORIZON_H)
    ratios = [b.g / a.g for a, b in zip(net.links, aged.links, strict=True)]
    # links: laser-ceramic bond, laser->lid, ceramic->lid, hot->sink (see families.py)
    assert ratios == pytest.approx([0.7, 1.0, 1.0, 0.7])
    assert aged.tec == net.tec and aged.q_laser == net.q_laser


def _trace(drv: SimDriver, currents: np.ndarray) -> np.ndarray:
    out = []
    with drv:
        drv.settle_at(25.0)
        for i in currents:
            drv.set_current(float(i))
            drv.clock.sleep_until(drv.clock.now() + 0.05)  # a virtual clock: no wait
            out.append(drv.read().truth["tc"])  # type: ignore[index]
    return np.array(out)


def test_aged_sim_is_the_plant_of_the_scaled_parameters() -> None:
    """A module fast-forwarded 20 kh behaves as a fresh one built from parameters scaled by hand."""
    fresh = module_params("paper", "SN7")
    by_hand = replace(fresh, g_cm=fresh.g_cm * 0.7, g_mh=fresh.g_mh * 0.7, g_ha=fresh.g_ha * 0.7,
                      r_ref=fresh.r_ref * 1.2, alpha_ref=fresh.alpha_ref * 0.95,
                      q_laser=fresh.q_laser * 1.2)
    u = np.random.default_rng(3).uniform(-1, 1, 300)
    aged = _trace(SimDriver(preset="paper", module="SN7", aging="combined", hours=HORIZON_H), u)
    ref = _trace(SimDriver(preset=by_hand, module=None), u)
    new = _trace(SimDriver(preset="paper", module="SN7"), u)
    assert np.allclose(aged, ref, atol=1e-9)
    assert np.max(np.abs(aged - new)) > 0.05  # and the aging is not negligible


def test_fast_forward_foreign_and_holding_current_moves() -> None:
    drv = SimDriver(preset="four-node", module="SN3", aging="combined")
    with drv:
        i0 = drv.settle_at(25.0)
        drv.fast_forward(HORIZON_H)
        assert drv.operating_hours == HORIZON_H
        q_fresh = family_network("four-node", "SN3").q_laser
        assert drv.plant.q_laser == pytest.approx(1.2 * q_fresh)
        i1 = drv.settle_at(25.0)
    assert abs(i1 - i0) > 0.01  # more load, less contact: a different holding current
    assert drv.describe()["aging"]["name"] == "combined"


def test_heat_load_disturbance_keeps_drifting_with_the_hours() -> None:
    drv = SimDriver(preset="paper", aging="laser-wear")
    with drv:
        drv.settle_at(25.0)
        base = drv.plant.q_laser  # what a run reads at its start
        drv.set_operating_hours(HORIZON_H)
        drv.set_heat_load(base + 0.05)  # the run sets base + disturbance every cycle
        assert drv.plant.q_laser == pytest.approx(1.2 * PAPER.q_laser + 0.05)


def test_long_hold_ages_the_module_during_the_run() -> None:
    sc = load_scenario("aging-hold")
    assert sc.aging_hours_per_s * sc.duration == pytest.approx(HORIZON_H, rel=1e-3)
    short = parse_scenario({"duration": 20.0, "setpoints": [[0.0, 25.0]],
                            "aging": {"hours_per_s": 100.0}}, "inline")
    drv = SimDriver(preset="paper", module="SN1", aging="combined", noise_k=0.0)
    with drv:
        res = run_closed_loop(drv, PidController(), short)
    # aged once a second of scenario time: the last update is at t = 19 s
    assert drv.operating_hours == pytest.approx(1900.0)
    # re-parametrised without a jump: the held node moves by under 1 mK a period throughout
    assert np.max(np.abs(np.diff(res.tc_true))) < 1e-3
    with pytest.raises(ConfigError, match="hours_per_s"):
        parse_scenario({"duration": 5, "setpoints": [[0.0, 25.0]], "aging": {"hours_per_s": 0}},
                       "x")
    with pytest.raises(ConfigError, match="ages the module"):
        require_aging(short, object())


def test_custom_aging_object() -> None:
    slow = Aging("slow", r=Trajectory(0.5, "linear", horizon_h=100.0))
    drv = SimDriver(preset="paper", aging=slow, hours=50.0)
    assert drv.params is not None and drv.params.r_ref == pytest.approx(1.25 * PAPER.r_ref)
