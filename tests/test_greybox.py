"""Grey-box identification: recovery on a synthetic sweep, bounds, identifiability, budget."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tecctl.estimate.greybox import (
    GreyBoxProblem,
    GreyBoxResult,
    Segment,
    choose_substeps,
    identify,
    make_batch,
    select_segments,
    simulate_batch,
)
from tecctl.log.loader import SweepLog
from tecctl.plant.params import get_preset, module_params
from tecctl.plant.threenode import ThreeNodePlant


def synthetic_log(preset: str = "paper", serial: str = "T1", n_runs: int = 10,
                  duration_s: float = 40.0, noise_k: float = 2e-4, seed: int = 1) -> SweepLog:
    """A sweep of random-step runs from the true plant (alpha at the datasheet value, so the
    scale fixed by the fit is the true one), each run starting at rest."""
    truth = replace(module_params(preset, serial), alpha_ref=get_preset(preset).alpha_ref)
    rng = np.random.default_rng(seed)
    dt, n = 0.1, round(duration_s / 0.1)
    n_hold = 40  # hold each level 4 s
    cur = np.repeat(rng.uniform(-0.8, 0.8, size=(n // n_hold + 1, n_runs)), n_hold, axis=0)[:n]
    cur[0] = 0.0
    tc0 = rng.uniform(20.0, 32.0, size=n_runs)
    sim = simulate_batch(truth, tc0, cur[:-1], dt, substeps=4)
    tc = np.vstack([tc0, sim]) + noise_k * rng.standard_normal((n, n_runs))
    data = {"run": np.repeat(np.arange(n_runs), n).astype(float),
            "t_s": np.tile(np.arange(n) * dt, n_runs),
            "tc_c": tc.T.ravel(), "i_set_a": cur.T.ravel(), "i_meas_a": cur.T.ravel(),
            "sim_tc_c": np.vstack([tc0, sim]).T.ravel()}
    meta = {"driver": "sim", "preset": preset, "module": serial, "sample_period_s": dt}
    log = SweepLog(path=Path("."), meta=meta, data=data)
    log.meta["_truth"] = truth.to_dict()
    return log


@pytest.fixture(scope="module")
def paper_fit() -> tuple[SweepLog, GreyBoxResult]:
    log = synthetic_log()
    return log, identify(log, noise_k=2e-4, seed=0)


def test_recovers_parameters(paper_fit: tuple[SweepLog, GreyBoxResult]) -> None:
    log, res = paper_fit
    truth = log.meta["_truth"]
    est = res.params.to_dict()
    # alpha is fixed at the true value here, so every well-identified parameter comes back
    for name in ("c_c", "c_m", "c_h", "g_cm", "g_mh", "g_ha", "r_ref"):
        assert est[name] == pytest.approx(truth[name], rel=0.01), name
    assert est["alpha_ref"] == truth["alpha_ref"]
    assert res.validation_rmse_mk < 0.5  # noise is 0.2 mK
    assert res.fit["validation_rmse_truth_mk"] < 0.2
    assert res.param_errors is not None and "c_c_per_alpha" in res.param_errors


def test_solution_is_a_minimum_of_the_robust_cost(paper_fit: tuple[SweepLog, GreyBoxResult]
                                                   ) -> None:
    """The reported parameters are a (local) minimum of the winning candidate's own objective,
    inside its bounds: stepping any fitted coordinate by ±2 % (log) or ±20 mK (ambient) raises the
    soft_l1 cost. The problem is rebuilt from what the result records (the winner's start, its
    prior width, the coordinates ``x`` relative to that start), not from a preset. A solver
    stopped early, a wrong Jacobian or a parameter pinned at a bound fails this."""
    from tecctl.plant.params import PlantParams

    log, res = paper_fit
    assert res.fit["at_bounds"] == []
    names = tuple(res.fit["x"])
    problem = GreyBoxProblem(PlantParams.from_dict(res.fit["start_params"]), make_batch(
        log.runs(), [Segment(r, n) for r, n in res.fit["segments"]]), log.period,
        res.fit["substeps"], 2e-4, res.fit["prior_sigma"], names, lag0=res.fit["lag0_s"])
    x = np.array([res.fit["x"][n] for n in names])

    def cost(x: np.ndarray) -> float:
        z = problem.residuals(x) ** 2 / 3.0**2  # soft_l1 with f_scale 3
        return float(np.sum(2.0 * (np.sqrt(1.0 + z) - 1.0)))

    c0 = cost(x)
    for k, name in enumerate(names):
        step = np.zeros(len(x))
        step[k] = 0.02  # log units (2 %), or K for the ambient offset
        assert cost(x + step) > c0 and cost(x - step) > c0, name
    # the search found the paper package's junction without being told the preset
    assert res.params.junction == get_preset("paper").junction
    assert res.validated and res.fit["best_physical"] == res.fit["serving"]


def test_identifiability_flags_scale_symmetry(paper_fit: tuple[SweepLog, GreyBoxResult]) -> None:
    _, res = paper_fit
    ident = res.identifiability
    null = ident["all_params"]["unidentifiable_directions"]
    # every capacity, conductance, alpha, R and the load, in equal measure
    scale = [d for d in null if "alpha_ref" in d["direction"] and len(d["direction"]) >= 10
             and np.ptp(np.abs(list(d["direction"].values()))) < 1e-3]
    assert scale, null
    assert scale[0]["relative_singular_value"] < 1e-7
    assert "alpha_ref" in ident["fixed"]
    fitted = ident["fitted"]
    assert "alpha_ref" not in fitted["names"]
    assert np.isfinite(fitted["condition_number"])
    json.dumps(ident)


def test_budget_uses_contiguous_run_prefixes() -> None:
    log = synthetic_log(n_runs=20, duration_s=60.0)
    runs = log.runs()
    segs, hold = select_segments(runs, 0.05, seed=3, holdout_fraction=0.2, period=0.1)
    segs2, hold2 = select_segments(runs, 0.05, seed=3, holdout_fraction=0.2, period=0.1)
    assert [(s.run, s.length) for s in segs] == [(s.run, s.length) for s in segs2]
    assert hold == hold2 and len(hold) == 4
    assert not {s.run for s in segs} & set(hold)
    used = sum(s.length for s in segs)
    assert used == round(0.05 * log.n_samples)
    assert all(s.length >= 300 or s.length == len(runs[s.run]["t_s"]) for s in segs[:-1])
    other, _ = select_segments(runs, 0.05, seed=4, holdout_fraction=0.2, period=0.1)
    assert [s.run for s in other] != [s.run for s in segs]


def test_budget_fit_reports_fraction_and_roundtrips() -> None:
    log = synthetic_log(n_runs=12, duration_s=50.0)
    # the bookkeeping is the search's, quick or not: the quick form keeps this test fast
    res = identify(log, budget=0.1, noise_k=2e-4, seed=0, quick=True)
    assert res.fraction_used == pytest.approx(0.1, abs=0.005)
    assert res.fit["n_samples_used"] == round(0.1 * log.n_samples)
    assert res.validation_rmse_mk < 5.0
    blob = json.dumps(res.to_dict())
    back = GreyBoxResult.from_dict(json.loads(blob))
    assert back.params == res.params
    assert back.validation_rmse_mk == res.validation_rmse_mk
    assert back.identifiability == json.loads(json.dumps(res.identifiability))


@pytest.mark.parametrize("preset", ["paper", "butterfly"])
def test_decimated_simulation_matches_fine_plant(preset: str) -> None:
    p = module_params(preset, "SN9")
    rng = np.random.default_rng(0)
    cur = np.repeat(rng.uniform(-0.5, 0.5, 30), 10)
    fast = ThreeNodePlant(p, dt=0.01)
    fast.reset(27.0)
    hidden0 = (np.array([fast.state.tm]), np.array([fast.state.th]))  # at rest: I = 0
    ref = []
    for i in cur:
        ref.append(fast.step(float(i), 0.1).tc)
    sim = simulate_batch(p, np.array([27.0]), cur[:, None], 0.1, choose_substeps(p, 0.1),
                         hidden0=hidden0)[:, 0]
    err = np.abs(sim - np.array(ref))  # a violent drive: the node swings by tens of kelvin
    assert np.max(err) < 1.5e-3 and np.sqrt(np.mean(err**2)) < 3e-4


def test_runs_start_settled_as_the_simulator_parks_them() -> None:
    """The initial hidden state of each simulated run is what SimDriver.start_run sets: the
    steady state of the holding current, or rest around a pinned Tc where none holds it."""
    from tecctl.plant.states import start_hidden
    from tecctl_drivers.sim import SimDriver

    tcs = [16.0, 19.0, 25.0, 31.0, 36.0, 40.0]
    drv = SimDriver(preset="paper", module="SN0001")
    want = []
    with drv:
        for tc in tcs:
            drv.start_run(tc)
            want.append((drv.plant.state.tm, drv.plant.state.th))
    tm, th = start_hidden(drv.params, np.array(tcs))
    assert np.allclose(tm, [w[0] for w in want], atol=1e-6)
    assert np.allclose(th, [w[1] for w in want], atol=1e-6)


def test_sensor_noise_estimate_recovers_the_simulated_noise_on_both_presets(tmp_path) -> None:
    """The validation threshold rests on this estimate: it must read the simulator's known
    sensor noise from the measured Tc alone, on the fast package too."""
    import subprocess
    import sys

    from tecctl.estimate.greybox import sensor_noise_k
    from tecctl.log import load_log
    from tecctl.plant.params import get_preset

    for preset in ("paper", "butterfly"):
        out = tmp_path / preset
        subprocess.run([sys.executable, "-m", "tecctl", "excite", "--driver", "sim", "--preset",
                        preset, "--profile", "calibration-small", "--duration", "300",
                        "--module", "SN0007", "--out", str(out), "--db", "none"],
                       check=True, capture_output=True)
        est = sensor_noise_k(load_log(out).runs())
        noise = get_preset(preset).noise_k
        assert abs(est - noise) / noise < 0.1, (preset, est)


def test_validation_verdict_is_ok_only_within_three_times_the_noise() -> None:
    from tecctl.estimate.greybox import validation_verdict

    assert validation_verdict(5.9, 0.002)["ok"]
    assert not validation_verdict(6.1, 0.002)["ok"]
    assert not validation_verdict(float("nan"), 0.002)["ok"]
    assert "> 3 x noise" in validation_verdict(50.0, 0.002)["reason"]


def test_quick_search_verdict_on_a_foreign_family(tmp_path: Path) -> None:
    """A short sweep of a family tecctl's model does not contain (a thermistor behind a sensor
    lag): whatever the quick search serves, ``ok`` is exactly "held-out free run within 3x the
    measured noise", a not-ok says why in one line, and the model-based controllers follow the
    verdict (mpc refuses a model that did not validate; ``auto`` then runs a PID)."""
    import subprocess
    import sys

    from tecctl.control.build import build_controller, choose_auto
    from tecctl.control.registry import ControllerResources
    from tecctl.control.resources import attach_greybox
    from tecctl.errors import ConfigError
    from tecctl.log import load_log

    out = tmp_path / "sweep"
    subprocess.run([sys.executable, "-m", "tecctl", "excite", "--driver", "sim", "--preset",
                    "lagged-sensor", "--profile", "calibration-small", "--duration", "120",
                    "--module", "SN0101", "--out", str(out), "--db", "none"],
                   check=True, capture_output=True)
    res = identify(load_log(out), budget=0.05, seed=0, quick=True)
    v = res.validation
    assert v["ok"] == (v["free_run_rmse_mk"] <= 3.0 * v["noise_mk"])
    assert res.fit["search"] and res.structure == res.state_model().structure
    back = GreyBoxResult.from_dict(json.loads(json.dumps(res.to_dict())))
    resources = ControllerResources()
    attach_greybox(resources, back)
    assert resources.greybox_model is not None
    assert resources.greybox_model.to_dict() == res.model
    if v["ok"]:
        assert choose_auto(resources) == ("mpc", None)
        build_controller("mpc", resources)
    else:
        assert "\n" not in v["reason"] and "> 3 x noise" in v["reason"]
        with pytest.raises(ConfigError, match="failed validation"):
            build_controller("mpc", resources)
        assert choose_auto(resources)[0] == "pid"
