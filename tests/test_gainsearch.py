"""tecctl's closed-loop 2-DOF gain search (`searched-pid`), the MPC's check on its model, and what
``auto`` picks from them. Developed on SN1xxx (the benchmarks evaluate SN0001-SN0012)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.control.autotune import AutotunedPid, autotune
from tecctl.control.build import build_controller, choose_auto
from tecctl.control.gainsearch import (
    SearchedPid,
    pattern_scenario,
    search_gains,
    trial_cost,
)
from tecctl.control.loop import run_closed_loop
from tecctl.control.registry import ControllerResources
from tecctl.control.tuning import TuneResult
from tecctl.control.verify import score_try, verify_gains
from tecctl.errors import ConfigError
from tecctl.plant.params import module_params
from tecctl_drivers.sim import SimDriver

SERIAL = "SN1001"


@pytest.fixture(scope="module")
def four_node() -> tuple[TuneResult, TuneResult]:
    """The rule's verified gains and a short search from them on a four-node module (a chain
    the identification does not assume)."""
    with SimDriver(preset="four-node", module=SERIAL) as drv:
        rule = verify_gains(drv, autotune(drv, "relay", "amigo", 25.0), 25.0)
        found = search_gains(drv, rule, 25.0, max_evals=40)
    assert found is not None
    return rule, found


def test_search_beats_the_rule_on_a_foreign_module_and_passes_its_check(
        four_node: tuple[TuneResult, TuneResult]) -> None:
    rule, found = four_node
    assert found.verified and found.rule == "2dof-search"
    assert found.test["search"]["evals"] <= 40
    check = pattern_scenario(25.0, 20.0)
    worst = {}
    for name, ctrl in (("rule", AutotunedPid(rule)), ("search", SearchedPid(found))):
        with SimDriver(preset="four-node", module=SERIAL, seed=7) as drv:  # other noise
            out = run_closed_loop(drv, ctrl, check)
        assert out.tc_true is not None
        metrics, _ = score_try(out.t, out.tc_true, check, {
            "max_settling_s": 10.0, "max_overshoot_k": 0.01, "osc_window_s": 5.0})
        worst[name] = metrics
    # faster than the rule on every change, within the check's overshoot limit
    assert worst["search"]["settling_worst_s"] < worst["rule"]["settling_worst_s"]
    assert max(worst["search"]["overshoot_each_mk"]) <= 10.0
    # the file keeps both, and the search's own check
    assert found.verification is not None and found.verification.passed


def test_trial_cost_penalises_overshoot_ripple_and_slowness() -> None:
    scen = pattern_scenario(25.0, 6.0)
    t = np.arange(0.0, scen.duration, 0.01)
    r = scen.setpoint_array(t)

    def response(tau: float, overshoot_k: float) -> np.ndarray:
        y = np.full_like(t, 25.0)
        prev = 25.0
        for (ts, v), end in zip(scen.setpoints[1:], [*(s for s, _ in scen.setpoints[2:]),
                                                      scen.duration], strict=True):
            m = (t >= ts) & (t < end)
            x = t[m] - ts
            # a bump past the setpoint once the approach is over: overshoot_k at x = 8 tau
            y[m] = v + (prev - v) * np.exp(-x / tau) + np.sign(v - prev) * overshoot_k * np.exp(
                -(((x - 8.0 * tau) / tau) ** 2))
            prev = v
        return y

    u = np.zeros_like(t)
    fast, _ = trial_cost(t, response(0.1, 0.0), u, scen, 0.006)
    slow, m_slow = trial_cost(t, response(0.3, 0.0), u, scen, 0.006)
    over, m_over = trial_cost(t, response(0.1, 0.03), u, scen, 0.006)
    noisy, m_noisy = trial_cost(t, response(0.1, 0.0), 0.2 * np.sin(40 * t), scen, 0.006)
    assert fast < slow < over and fast < noisy
    assert m_over["overshoot_mk"] == pytest.approx(30.0, rel=0.05)
    assert m_noisy["tail_current_std_ma"] > 100.0
    assert m_slow["settling_worst_s"] > 0.3 * np.log(300.0) - 0.05  # 3 K to 10 mK at tau 0.3
    assert r[np.searchsorted(t, 1.0)] == 27.0


def test_gains_file_round_trips_with_the_search_and_reads_old_files(
        four_node: tuple[TuneResult, TuneResult], tmp_path: Path) -> None:
    rule, found = four_node
    both = TuneResult.from_dict({**rule.to_dict(), "searched": found.to_dict()})
    both.save(tmp_path / "g.json")
    back = TuneResult.load(tmp_path / "g.json")
    assert back == both and back.searched == found and back.searched.prefilter_s is not None
    old = json.loads((tmp_path / "g.json").read_text())
    for key in ("searched", "prefilter_s"):
        old.pop(key)
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert TuneResult.load(tmp_path / "old.json").searched is None


def test_auto_prefers_the_searched_gains_and_searched_pid_refuses_a_file_without_them(
        four_node: tuple[TuneResult, TuneResult]) -> None:
    rule, found = four_node
    plain = ControllerResources(tuning=rule)
    assert choose_auto(plain)[0] == "autotuned-pid"
    with pytest.raises(ConfigError, match="verified closed-loop search"):
        build_controller("searched-pid", plain)
    both = ControllerResources(tuning=TuneResult.from_dict(
        {**rule.to_dict(), "searched": found.to_dict()}))
    name, why = choose_auto(both)
    assert name == "searched-pid" and why is not None and "no identified model" in why
    ctrl = build_controller("auto", both)
    assert isinstance(ctrl, SearchedPid) and ctrl.tuning.kp == pytest.approx(found.kp)


@pytest.mark.parametrize(("preset", "passes"), [("paper", True), ("butterfly", False)])
def test_mpc_runs_under_auto_only_where_it_passes_its_check_on_the_model(
        preset: str, passes: bool) -> None:
    """On the butterfly network the MPC overshoots its own model by ~100 mK (and the module by
    as much): ``auto`` passes it over, saying why; on the paper's network it passes."""
    res = ControllerResources(greybox=module_params(preset, SERIAL))
    name, why = choose_auto(res)
    assert res.mpc_check is not None and res.mpc_check["passed"] is passes
    if passes:
        assert (name, why) == ("mpc", None)
    else:
        assert name == "pid" and why is not None and "overshoot" in why
        assert max(res.mpc_check["metrics"]["overshoot_each_mk"]) > 10.0


def test_tune_cli_writes_the_search_and_no_search_leaves_it_out(tmp_path: Path) -> None:
    runner = CliRunner()
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    r1 = runner.invoke(app, ["tune", "--out", str(a), "--preset", "butterfly", "--module", SERIAL,
                             "--search-evals", "12", "--json"])
    assert r1.exit_code == 0, r1.output
    found = TuneResult.load(a).searched
    assert found is not None and found.verified and found.test["search"]["evals"] <= 12
    r2 = runner.invoke(app, ["tune", "--out", str(b), "--preset", "butterfly", "--module", SERIAL,
                             "--no-search"])
    assert r2.exit_code == 0, r2.output
    got = TuneResult.load(b)
    assert got.searched is None and got.test["search"] == "off"
    r3 = runner.invoke(app, ["tune", "--out", str(b), "--force", "--search-evals", "1"])
    assert r3.exit_code == 2 and "--search-evals" in r3.output and "Traceback" not in r3.output


def test_a_trial_the_driver_stops_is_infeasible_and_too_many_stop_the_search(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The runaway watch or the window may stop a wild trial (output off, LimitTrip): the search
    scores it infeasible and goes on, re-prerolling; more than MAX_TRIPS such stops mean the
    module, not the gains, and the search stops as every loop does."""
    import tecctl.control.gainsearch as gs
    from tecctl.errors import LimitTrip

    real = gs.run_closed_loop
    calls = {"n": 0}

    def tripping(every: int) -> Any:
        def run(*args: Any, **kwargs: Any) -> Any:
            calls["n"] += 1
            if calls["n"] % every == 1:
                raise LimitTrip("runaway: cold side moving against a saturated current")
            return real(*args, **kwargs)
        return run

    with SimDriver(preset="butterfly", module=SERIAL) as drv:
        rule = verify_gains(drv, autotune(drv, "relay", "amigo", 25.0), 25.0)
        monkeypatch.setattr(gs, "run_closed_loop", tripping(5))  # trials 1, 6, 11 stop
        found = gs.search_gains(drv, rule, 25.0, max_evals=12)
        assert found is not None and found.verified
        assert len(found.test["search"]["trips"]) == 3
        calls["n"] = 0
        monkeypatch.setattr(gs, "run_closed_loop", tripping(2))  # every other trial stops
        with pytest.raises(LimitTrip):
            gs.search_gains(drv, rule, 25.0, max_evals=12)
