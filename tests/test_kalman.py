"""UKF / EKF estimators: tracking of the hidden nodes, P stays symmetric PD, heat-load state."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tecctl.estimate.kalman import (
    EkfEstimator,
    UkfEstimator,
    evaluate_on_log,
    make_estimator,
    run_estimator,
)
from tecctl.log.loader import SweepLog
from tecctl.plant.params import PlantParams, module_params
from tecctl.plant.threenode import ThreeNodePlant, holding_current

DT = 0.01


def closed_loop(p: PlantParams, duration_s: float = 30.0, step_at: float = 2.0,
                load_step_at: float = 15.0, load_step_w: float = 0.04, seed: int = 0
                ) -> dict[str, np.ndarray]:
    """A PI (back-calculation anti-windup) on the true plant: 25 -> 27 °C step, then a heat-load
    step; 2 mK sensor noise. ``current[k]`` is held from sample k to k+1."""
    plant = ThreeNodePlant(p, dt=DT)
    plant.reset(25.0)
    rng = np.random.default_rng(seed)
    n = round(duration_s / DT)
    out = {k: np.empty(n) for k in ("meas", "current", "tc", "tm", "th", "q")}
    integ = holding_current(p, 25.0)
    for k in range(n):
        t = k * DT
        if t >= load_step_at:
            plant.q_laser = p.q_laser + load_step_w
        s = plant.state
        meas = s.tc + 0.002 * rng.standard_normal()
        e = (27.0 if t >= step_at else 25.0) - meas
        u = 0.5 * e + integ
        sat = min(1.5, max(-1.5, u))
        integ += 1.0 * e * DT + 0.5 * (sat - u)
        for key, v in (("meas", meas), ("current", sat), ("tc", s.tc), ("tm", s.tm),
                       ("th", s.th), ("q", plant.q_laser)):
            out[key][k] = v
        plant.step(sat)
    return out


@pytest.fixture(scope="module")
def traj() -> tuple[PlantParams, dict[str, np.ndarray]]:
    p = module_params("paper", "SN0001")
    return p, closed_loop(p)


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_tracks_hidden_nodes(kind: str, traj: tuple[PlantParams, dict[str, np.ndarray]]) -> None:
    p, tr = traj
    est = make_estimator(kind, p)
    truth = {k: tr[k] for k in ("tc", "tm", "th", "q")}
    run = run_estimator(est, tr["meas"], tr["current"], DT, truth)
    # measured with the defaults on this trajectory: Tc ~0.7, Tm ~5, Th ~10 mK
    assert run.rmse_mk["tc"] < 1.5
    assert run.rmse_mk["tm"] < 15.0
    assert run.rmse_mk["th"] < 30.0
    assert run.max_asym_p == 0.0
    assert run.min_eig_p > 0.0
    # heat-load state: converged within 8 s of the +40 mW step
    k = round(23.0 / DT)
    q_est = run.x[k:, 3] + p.q_laser
    assert np.max(np.abs(q_est - tr["q"][k:])) < 0.008
    k0 = round(14.9 / DT)
    assert abs(run.x[k0, 3]) < 0.008  # before the step: no spurious load


def test_ukf_and_ekf_agree(traj: tuple[PlantParams, dict[str, np.ndarray]]) -> None:
    p, tr = traj
    a = run_estimator(UkfEstimator(p), tr["meas"][:800], tr["current"][:800], DT)
    b = run_estimator(EkfEstimator(p), tr["meas"][:800], tr["current"][:800], DT)
    assert np.max(np.abs(a.x[:, :3] - b.x[:, :3])) < 0.01


def test_wrong_initial_hidden_state_converges() -> None:
    p = module_params("butterfly", "SN7")
    tr = closed_loop(p, duration_s=20.0, load_step_at=99.0)
    est = UkfEstimator(p)
    est.reset(float(tr["meas"][0]), tm=tr["tm"][0] + 0.3, th=tr["th"][0] - 0.3)
    run = run_estimator(est, tr["meas"], tr["current"], DT, reset=False,
                        truth={k: tr[k] for k in ("tm", "th")}, skip_s=10.0)
    assert run.rmse_mk["tm"] < 20.0 and run.rmse_mk["th"] < 40.0


def test_step_returns_posterior_and_settings() -> None:
    p = module_params("paper", None)
    est = UkfEstimator(p, meas_std_k=0.001, q_dist_w=1e-3)
    est.reset(25.0)
    x = est.step(25.001, -0.08, DT)
    assert x.shape == (4,) and np.allclose(x, est.x)
    x[0] = 99.0  # a copy
    assert est.tc != 99.0
    cfg = est.config()
    assert cfg["meas_std_k"] == 0.001 and cfg["q_dist_w_per_sqrt_s"] == pytest.approx(1e-3)
    with pytest.raises(ValueError):
        UkfEstimator(p, meas_std_k=0.0)
    with pytest.raises(ValueError):
        make_estimator("kf", p)


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_adaptive_process_noise_opens_on_model_error_only(kind: str) -> None:
    """With the module's own model the averaged NIS stays near 1 and Q is (almost always) left
    alone; with another module's model the step's innovations open Q up, and the filter follows
    the measured Tc more closely through the transient than with a fixed Q."""
    p_true = module_params("paper", "SN0002")
    tr = closed_loop(p_true, duration_s=12.0, load_step_at=99.0)
    scales = {}
    for label, p_model in (("own", p_true), ("other", module_params("paper", "SN0001"))):
        est = make_estimator(kind, p_model, q_dist_w=3e-4, q_boost=100.0)
        est.reset(float(tr["meas"][0]))
        s = []
        for z, u in zip(tr["meas"], tr["current"], strict=True):
            est.step(float(z), float(u), DT)
            s.append(est.q_scale)
        scales[label] = np.array(s)
    assert np.mean(scales["own"] > 1.0) < 0.05
    assert scales["other"].max() > 100.0
    assert est.config()["q_boost"] == 100.0
    # the transient: Tc estimate error of the adaptive vs the fixed filter on the wrong model
    errs = []
    for boost in (100.0, 1.0):
        est = make_estimator(kind, module_params("paper", "SN0001"), q_dist_w=3e-4, q_boost=boost)
        est.reset(float(tr["meas"][0]))
        e = [est.step(float(z), float(u), DT)[0] - tc
             for z, u, tc in zip(tr["meas"], tr["current"], tr["tc"], strict=True)]
        errs.append(float(np.sqrt(np.mean(np.square(e[200:400])))))
    assert errs[0] < 0.7 * errs[1]
    with pytest.raises(ValueError):
        make_estimator(kind, p_true, q_boost=0.5)


def test_evaluate_on_log_reports_hidden_rmse() -> None:
    p = module_params("paper", "SN0001")
    # a sweep-like log at 0.1 s: two short open-loop runs from rest, with simulator truth
    rows: dict[str, list[float]] = {k: [] for k in ("run", "t_s", "tc_c", "i_set_a", "i_meas_a",
                                                    "sim_tc_c", "sim_tm_c", "sim_th_c")}
    rng = np.random.default_rng(2)
    for r, (tc0, amp) in enumerate(((24.0, 0.6), (30.0, -0.5))):
        plant = ThreeNodePlant(p, dt=DT)
        plant.reset(tc0)
        for k in range(300):
            s = plant.state
            i = amp if (k // 50) % 2 == 0 else 0.0
            for key, v in (("run", r), ("t_s", 0.1 * k), ("tc_c", s.tc + 0.002 *
                           rng.standard_normal()), ("i_set_a", i), ("i_meas_a", i),
                           ("sim_tc_c", s.tc), ("sim_tm_c", s.tm), ("sim_th_c", s.th)):
                rows[key].append(float(v))
            plant.step(i, 0.1)
    log = SweepLog(path=Path("."), meta={"sample_period_s": 0.1},
                   data={k: np.array(v) for k, v in rows.items()})
    rep = evaluate_on_log(log, p, "ekf")
    assert len(rep["runs"]) == 2
    assert rep["rmse_mk"]["tm"] < 30.0 and rep["rmse_mk"]["th"] < 60.0


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_filters_run_on_a_lagged_and_an_lti_model(kind: str) -> None:
    """The filters take any serving model of the protocol: n states + the disturbance. On a
    sensor-lagged module filtered with its own model, the estimate follows the noisy reading
    to well within the noise, and the disturbance state stays near zero."""
    from tecctl.estimate.kalman import make_estimator, run_estimator
    from tecctl.plant.params import module_params
    from tecctl.plant.statemodel import LaggedSensorModel, lti_from_plant, simulate_lagged

    p = module_params("butterfly", "SN0003")
    lagged = LaggedSensorModel(p, 0.3)
    rng = np.random.default_rng(5)
    dt = 0.01
    cur = np.repeat(rng.uniform(-0.4, 0.4, size=20), 50)
    y = simulate_lagged(p, 0.3, np.array([25.0]), cur[:, None], dt)[:, 0]
    meas = np.concatenate([[25.0], y[:-1]]) + 0.002 * rng.standard_normal(len(cur))
    est = make_estimator(kind, lagged)
    assert est.x.shape == (5,) and est.P.shape == (5, 5)
    run = run_estimator(est, meas, cur, dt)
    err = run.x[100:, 0] - np.concatenate([[25.0], y[:-1]])[100:]
    assert np.sqrt(np.mean(err**2)) < 0.002
    assert abs(run.x[-1, -1]) < 0.05
    lti = lti_from_plant(lagged, t0=25.0)
    assert lti is not None
    est = make_estimator(kind, lti)
    assert est.x.shape == (lti.n_states + 1,)
    assert np.all(np.isfinite(run_estimator(est, meas, cur, dt).x))
