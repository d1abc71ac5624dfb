"""Closed-loop pieces: metrics on signals with known answers, scenarios, the blend, the
feedforward inversion, and the loop's safety on every way out."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.control.build import build_controller
from tecctl.control.controllers import PidController
from tecctl.control.hybrid import (
    BisectionInverter,
    HybridController,
    LagHistory,
    ReferenceModel,
    RowModel,
    SurrogateInverter,
    blend_weights,
    paper_hybrid,
    pull_hybrid,
)
from tecctl.control.loop import run_closed_loop
from tecctl.control.metrics import compute_metrics
from tecctl.control.registry import ControllerResources
from tecctl.control.scenarios import Scenario, load_scenario, parse_scenario
from tecctl.errors import ConfigError, LimitTrip
from tecctl.log import load_log
from tecctl.plant.onenode import OneNodeParams, onenode_dtdt
from tecctl_drivers.base import Limits
from tecctl_drivers.sim import SimDriver

runner = CliRunner()


def _step_scenario() -> Scenario:
    return Scenario("s", "", 20.0, 25.0, [(0.0, 25.0), (5.0, 27.0)])


def test_metrics_of_an_exponential_approach() -> None:
    sc = _step_scenario()
    t = np.arange(0, 20, 0.01)
    tau = 1.0
    tc = np.where(t < 5, 25.0, 27.0 - 2.0 * np.exp(-(t - 5) / tau))
    m = compute_metrics(t, tc, sc)
    # |e| = 2 exp(-t/tau) <= 0.010 K  ->  t = tau ln(200)
    assert m["settling_s"] == pytest.approx(math.log(200.0), abs=0.02)
    assert m["settling_2pct_s"] == pytest.approx(math.log(2 / 0.04), abs=0.02)
    assert m["overshoot_mk"] == 0.0
    # mean of 2 exp(-(t-5)) over the last 10 s, t in [10, 20)
    assert m["ss_error_mk"] == pytest.approx(1e3 * 2 * (math.exp(-5) - math.exp(-15)) / 10, rel=0.01)
    expected_rmse = math.sqrt(np.mean(np.where(t < 5, 0.0, 4 * np.exp(-2 * (t - 5) / tau))))
    assert m["rmse_mk"] == pytest.approx(1e3 * expected_rmse, rel=1e-6)


def test_overshoot_stability_and_unsettled() -> None:
    sc = _step_scenario()
    t = np.arange(0, 20, 0.01)
    tc = np.where(t < 5, 25.0, 27.0 + 0.05 * np.sin(2 * np.pi * 0.5 * (t - 5)))
    m = compute_metrics(t, tc, sc)
    assert m["overshoot_mk"] == pytest.approx(50.0, abs=0.1)
    assert m["stability_mk"] == pytest.approx(100.0, abs=0.5)
    assert math.isnan(m["settling_s"])


def test_disturbance_peak_and_recovery() -> None:
    doc = {"duration": 40.0, "setpoints": [[0.0, 25.0]],
           "disturbances": [{"kind": "current", "start": 10.0, "duration": 1.0, "amplitude": 0.4}]}
    sc = parse_scenario(doc, "inline")
    t = np.arange(0, 40, 0.01)
    e = np.where(t >= 10, 0.1 * np.exp(-(t - 10) / 2.0), 0.0)
    m = compute_metrics(t, 25.0 + e, sc)
    assert m["peak_dev_mk"] == pytest.approx(100.0, abs=0.1)
    assert m["recovery_s"] == pytest.approx(2.0 * math.log(10.0), abs=0.02)


def test_builtin_scenarios_and_bad_ones(tmp_path) -> None:
    for name in ("step", "tracking", "disturbance", "laser-bias-step"):
        sc = load_scenario(name)
        assert sc.duration > 0 and sc.setpoints[0][0] == 0.0
    assert [v for _, v in load_scenario("tracking").setpoints] == [25, 27, 24, 26, 25]
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = [")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_scenario(str(bad))
    with pytest.raises(ConfigError, match="first setpoint"):
        parse_scenario({"duration": 5, "setpoints": [[1.0, 25.0]]}, "x")
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("no-such-scenario")


def test_blend_schedule() -> None:
    assert blend_weights(2.0) == pytest.approx((0.2, 0.8))
    assert blend_weights(0.01) == pytest.approx((0.8, 0.2))
    a_ff, a_fb = blend_weights(0.525)
    assert a_ff + a_fb == pytest.approx(1.0) and a_ff == pytest.approx(0.5)


def test_lag_history_indexes_half_and_one_second_back() -> None:
    h = LagHistory(0.5, 0.01)
    h.reset(0.0, 0.0)
    for k in range(1, 201):
        h.push(float(k), -float(k))
    t1, u1, t2, u2 = h.lagged()
    assert (t1, u1, t2, u2) == (150.0, -150.0, 100.0, -100.0)


def test_inverter_finds_the_current_of_a_known_model() -> None:
    p = OneNodeParams(a=0.02, r=0.5, q=0.3, k=0.1, t_amb=25.0)

    def model(rows: np.ndarray) -> np.ndarray:
        return onenode_dtdt(p, rows[:, 1], rows[:, 2])

    inv = SurrogateInverter(1.5)
    hist = LagHistory(0.5, 0.01)
    hist.reset(26.0, 0.0)
    rm = RowModel(model)

    def f(u: np.ndarray) -> np.ndarray:
        return rm.rates(u, 0.0, 26.0, hist)

    for target in (-2.0, 0.0, 1.5):
        u = inv.solve(target, f)
        assert onenode_dtdt(p, 26.0, u) == pytest.approx(target, abs=2e-3)
    # unreachable target saturates at the bound closest to it
    assert inv.solve(1e3, f) == pytest.approx(1.5)


def _oracle_runs(scenario: str) -> dict[str, dict[str, float]]:
    sc = load_scenario(scenario)
    out = {}
    for name in ("pid", "oracle+pid"):
        d = SimDriver(preset="paper", module="SN0001", seed=2)

        def oracle(rows: np.ndarray, d: SimDriver = d) -> np.ndarray:
            s = d.plant.state
            return np.array([d.plant._rhs(s.tc, s.tm, s.th, u, d.plant.q_laser, d.plant.t_amb)[0]
                             for u in rows[:, 2]])

        ctrl = PidController() if name == "pid" else HybridController(oracle, name)
        with d:
            out[name] = run_closed_loop(d, ctrl, sc).metrics
        assert not d.output_enabled
    return out


def test_hybrid_with_an_oracle_model_settles_and_recovers_faster_than_pid() -> None:
    """With a perfect surrogate (the plant's own instantaneous dT_c/dt, hidden nodes included)
    the hybrid must settle the step, hold it and recover from the pulses far faster than the
    paper's detuned PID: this checks the inversion, the blend and the reference trajectory."""
    step = _oracle_runs("step")
    assert step["oracle+pid"]["settling_s"] < 0.25 * step["pid"]["settling_s"]
    assert step["oracle+pid"]["ss_error_mk"] < 0.5 * step["pid"]["ss_error_mk"]
    dist = _oracle_runs("disturbance")
    assert dist["oracle+pid"]["recovery_s"] < 0.5 * dist["pid"]["recovery_s"]


def test_reference_trajectory_follows_the_setpoint() -> None:
    ref = ReferenceModel(tau_s=0.5, max_rate_ks=2.0, tau_track_s=0.3, tau_int_s=None)
    ref.reset(25.0)
    r_f, rate = ref.update(27.0, 25.0, 0.01)
    assert rate == pytest.approx(2.0 + (r_f - 25.0) / 0.3)  # rate-limited at first
    for _ in range(1000):
        r_f, rate = ref.update(27.0, r_f, 0.01)
    assert r_f == pytest.approx(27.0, abs=1e-6) and abs(rate) < 1e-5


def test_build_controller_errors() -> None:
    with pytest.raises(ConfigError, match="needs a PINN surrogate: --model DIR"):
        build_controller("pinn+pid", ControllerResources())
    with pytest.raises(ConfigError, match="unknown controller"):
        build_controller("fuzzy", ControllerResources())


def test_limit_trip_in_the_loop_disables_the_output() -> None:
    drv = SimDriver(preset="paper", limits=Limits(tc_max_c=26.0))
    with pytest.raises(LimitTrip), drv:
        run_closed_loop(drv, PidController(), load_scenario("step"))
    assert not drv.output_enabled and drv.applied_current() == 0.0


def test_the_logs_durable_writes_happen_with_the_output_off(tmp_path) -> None:
    """The begin/end-of-run meta.json writes are fsynced (a busy disk stretches them past a
    board's 0.5 s watchdog): the output is enabled only after the first and disabled before the
    last, so the board is never left unattended with its output on while the host writes."""
    from tecctl.control.loop import CONTROL_COLUMNS
    from tecctl.log.writer import LogWriter

    drv = SimDriver(preset="paper")
    writer = LogWriter(tmp_path / "log", {"kind": "control"}, with_truth=True,
                       extra_columns=CONTROL_COLUMNS)
    seen: list[bool] = []
    writer.meta_writer = lambda path, text: seen.append(drv.output_enabled)
    with drv:
        run_closed_loop(drv, PidController(), load_scenario("step"), writer=writer)
        assert not drv.output_enabled and drv.applied_current() == 0.0
    writer.close(True)
    assert seen == [False, False]


def test_control_cli_compare_json_and_log(tmp_path) -> None:
    res = runner.invoke(app, ["control", "--compare", "pid,is-pid", "-s", "step", "--module",
                              "SN0002", "--json", "--log", str(tmp_path / "log")])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert set(data["controllers"]) == {"pid", "is-pid"}
    for row in data["controllers"].values():
        assert "settling_s" in row and row["rmse_mk"] > 0 and row["overshoot_mk"] >= 0
    log = load_log(tmp_path / "log" / "pid")
    assert log.meta["kind"] == "control" and "setpoint_c" in log.data
    assert log.n_samples == round(load_scenario("step").duration / 0.01)


def test_control_cli_bad_input(tmp_path) -> None:
    res = runner.invoke(app, ["control", "-c", "pinn+pid"])
    assert res.exit_code != 0 and "need --model" in res.output
    res = runner.invoke(app, ["control", "-c", "pid", "-s", "nope"])
    assert res.exit_code != 0 and "unknown scenario" in res.output
    assert "Traceback" not in res.output


def test_control_cli_trip_keeps_the_log(tmp_path) -> None:
    res = runner.invoke(app, ["control", "-c", "pid", "-s", "step", "--tc-max", "26.5",
                              "--log", str(tmp_path / "trip")])
    assert res.exit_code == 4 and "outside the window" in res.output
    log = load_log(tmp_path / "trip", allow_incomplete=True)
    assert not log.meta["complete"] and "limit trip" in log.meta["end_reason"].lower()
    assert log.n_samples > 100


def test_lag_history_period_means() -> None:
    h = LagHistory(0.5, 0.01)
    h.reset(0.0, 0.0)
    for k in range(1, 201):
        h.push(float(k), float(k))
    t1, u1, t2, u2 = h.lagged_mean_u()
    assert t1 == 150.0 and t2 == 100.0
    assert u1 == pytest.approx(np.mean(np.arange(151, 201)))  # the last 50 periods
    assert u2 == pytest.approx(np.mean(np.arange(101, 151)))


def test_single_pass_search_matches_a_deep_bisection_on_a_curved_model() -> None:
    """The default one-pass 33-point search with quadratic refinement against a 14-level
    bisection, on a model with curvature in u and a non-polynomial term."""

    def f(u: np.ndarray) -> np.ndarray:
        return 0.2 + 6.0 * u + 1.5 * u * u + 0.3 * np.sin(3.0 * u)

    ref = SurrogateInverter(points=3, rounds=14)
    fast = SurrogateInverter()
    for target in np.linspace(-3.0, 8.0, 23):
        assert fast.solve(float(target), f) == pytest.approx(ref.solve(float(target), f), abs=2e-3)


def test_control_and_tune_reject_bad_limits_in_one_line(tmp_path) -> None:
    for args in (["control", "-c", "pid", "--tc-max", "-20", "--db", "none"],
                 ["tune", "--out", str(tmp_path / "g.json"), "--tc-min", "90"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "invalid safety limits" in res.output
        assert "Traceback" not in res.output


def fake_model_dir(tmp_path, ok: bool | None) -> str:
    """A `tecctl fit` model directory holding only the grey-box entry (the true SN0001
    parameters), with a passed, failed or (None) missing validation verdict."""
    from tecctl.estimate.greybox import GreyBoxResult
    from tecctl.plant.params import module_params

    verdict = {} if ok is None else {"ok": ok, "reason": "free-run RMSE 1715.0 mK > 3 x noise"
                                     if not ok else "fine"}
    gb = GreyBoxResult(module_params("paper", "SN0001"), 1715.0, 0.2, {}, validation=verdict)
    d = tmp_path / f"model_{ok}"
    d.mkdir()
    (d / "meta.json").write_text(json.dumps({"variant": "pinn", "greybox": gb.to_dict()}))
    return str(d)


def short_step_file(tmp_path) -> str:
    p = tmp_path / "s.toml"
    p.write_text('name = "s"\nduration = 1.0\nsetpoints = [[0.0, 25.0], [0.2, 25.5]]\n')
    return str(p)


def test_mpc_refuses_an_unvalidated_model_in_one_line(tmp_path) -> None:
    for ok in (False, None):  # failed, or an old artifact without a verdict
        res = runner.invoke(app, ["control", "-c", "mpc", "--model", fake_model_dir(tmp_path, ok),
                                  "-s", short_step_file(tmp_path)])
        assert res.exit_code == 2, res.output
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and "validation" in lines[0]
        assert "-c pid" in lines[0] and "refit" in lines[0] and "Traceback" not in res.output


def test_auto_runs_mpc_on_a_validated_model_and_falls_back_saying_so(tmp_path) -> None:
    scen = short_step_file(tmp_path)
    res = runner.invoke(app, ["control", "--model", fake_model_dir(tmp_path, True), "-s", scen,
                              "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["controller_used"] == "mpc" and data["fallback_reason"] is None
    assert set(data["controllers"]) == {"mpc"}
    res = runner.invoke(app, ["control", "--model", fake_model_dir(tmp_path, False), "-s", scen,
                              "--json", "--log", str(tmp_path / "log")])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["controller_used"] == "pid" and "failed validation" in data["fallback_reason"]
    assert set(data["controllers"]) == {"pid"} and "running pid, not mpc" in res.stderr
    assert load_log(tmp_path / "log").meta["controller_used"] == "pid"


def test_compare_with_an_impossible_row_still_runs_the_others(tmp_path) -> None:
    res = runner.invoke(app, ["control", "--compare", "pid,mpc,is-pid", "--model",
                              fake_model_dir(tmp_path, False), "-s", short_step_file(tmp_path),
                              "--json"])
    assert res.exit_code == 2, res.output  # the failed row's exit code
    rows = json.loads(res.stdout)["controllers"]
    assert rows["mpc"]["status"] == "failed" and "validation" in rows["mpc"]["reason"]
    for name in ("pid", "is-pid"):
        assert rows[name]["status"] == "ok" and rows[name]["rmse_mk"] > 0
    res = runner.invoke(app, ["control", "--compare", "pid,mpc", "-s", short_step_file(tmp_path)])
    assert res.exit_code == 2 and "failed" in res.stdout and "Traceback" not in res.output


def test_supervisor_events_reach_json_and_log_and_can_be_turned_off(tmp_path) -> None:
    scen = short_step_file(tmp_path)
    res = runner.invoke(app, ["control", "-c", "pid", "-s", scen, "--json", "--log",
                              str(tmp_path / "sup")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["controllers"]["pid"]["supervisor_events"] == []
    assert load_log(tmp_path / "sup").meta["supervisor_events"] == []
    res = runner.invoke(app, ["control", "-c", "pid", "-s", scen, "--json", "--no-supervisor"])
    assert res.exit_code == 0 and "supervisor_events" not in json.loads(res.stdout)["controllers"]["pid"]


def _curved(u: np.ndarray) -> np.ndarray:
    return 0.2 + 6.0 * u + 1.5 * u * u + 0.3 * np.sin(3.0 * u)


def test_bisection_inverter_is_the_papers_bounded_bisection() -> None:
    """Against the closed-form-free root of a monotonic curved model found by a 40-level
    bisection: within the tolerance, in the paper's 10-15 iterations; unreachable targets take
    the nearer bound."""
    inv = BisectionInverter(1.5, tol_a=5e-4)
    deep = BisectionInverter(1.5, tol_a=1e-12)
    for target in np.linspace(-3.0, 8.0, 23):
        u = inv.solve(float(target), _curved)
        assert 10 <= inv.iterations <= 15
        assert u == pytest.approx(deep.solve(float(target), _curved), abs=5e-4)
    assert inv.solve(1e3, _curved) == 1.5 and inv.solve(-1e3, _curved) == -1.5
    assert inv.iterations == 0


def test_grid_inverter_agrees_with_the_bisection() -> None:
    """The +pull hybrid's one-pass grid search against the paper's bisection."""
    grid, bis = SurrogateInverter(), BisectionInverter(tol_a=1e-9)
    for target in np.linspace(-3.0, 8.0, 23):
        assert grid.solve(float(target), _curved) == pytest.approx(
            bis.solve(float(target), _curved), abs=2e-3)


def test_paper_reference_asks_for_the_trajectory_slope_only() -> None:
    """Without a pull the desired rate is the shaped setpoint's slope, whatever the measurement."""
    a, b = ReferenceModel(tau_s=0.5, max_rate_ks=2.0), ReferenceModel(tau_s=0.5, max_rate_ks=2.0)
    a.reset(25.0)
    b.reset(25.0)
    for k in range(300):
        ra, rate_a = a.update(27.0, 25.0, 0.01)       # the plant never moves
        rb, rate_b = b.update(27.0, 25.0 + 0.01 * k, 0.01)
        assert (ra, rate_a) == (rb, rate_b)
    # first-order approach once the rate limit no longer binds
    assert rate_a == pytest.approx((27.0 - (ra - rate_a * 0.01)) / 0.5)


def _one_node_rows(rows: np.ndarray) -> np.ndarray:
    p = OneNodeParams(a=0.02, r=0.5, q=0.3, k=0.1, t_amb=25.0)
    return onenode_dtdt(p, rows[:, 1], rows[:, 2])


def test_paper_hybrid_blends_and_feeds_back_on_the_setpoint_error() -> None:
    """Right after a 2 K step the paper's hybrid sees |r − T| = 2 K > 1 K (a_fb = 0.8) and its PID
    acts on r − T; the +pull hybrid's blend and PID see the trajectory error r_f − T (small)."""
    paper, pull = paper_hybrid(_one_node_rows, "p"), pull_hybrid(_one_node_rows, "q")
    assert isinstance(paper.inverter, BisectionInverter)
    assert isinstance(pull.inverter, SurrogateInverter)
    for c in (paper, pull):
        c.reset(25.0, 0.0)
        c.update(27.0, 25.0, 0.0, 0.01)
    assert paper.last["alpha_ff"] == pytest.approx(0.2)
    assert pull.last["alpha_ff"] > 0.75
    assert paper.last["u_fb"] > 10 * abs(pull.last["u_fb"])


class _FakePredictor:
    variant = "pinn"
    lag_s = 0.5

    def __init__(self) -> None:
        self.meta = {"target_stencil": "central"}

    def dtdt(self, **kw: object) -> np.ndarray:
        return np.asarray(kw["u"], dtype=float)


def test_registry_builds_the_paper_hybrid_and_the_pull_variant_apart() -> None:
    res = ControllerResources(surrogates={"pinn": _FakePredictor()})
    paper, pull = build_controller("pinn+pid", res), build_controller("pinn+pid+pull", res)
    assert isinstance(paper, HybridController) and isinstance(pull, HybridController)
    assert not paper.feedback_on_trajectory and paper.reference.tau_track_s is None
    assert isinstance(paper.inverter, BisectionInverter)
    assert pull.feedback_on_trajectory and pull.reference.tau_track_s is not None
    assert (paper.name, pull.name) == ("pinn+pid", "pinn+pid+pull")
