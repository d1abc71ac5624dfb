"""autotuned-pid: relay and step tests through the Driver API on the sim's virtual clock."""

from __future__ import annotations

import pytest

from tecctl.control.autotune import AutotunedPid, Fopdt, TuneResult, autotune, tuning_rule
from tecctl.control.loop import run_closed_loop
from tecctl.control.scenarios import Scenario
from tecctl.errors import ConfigError
from tecctl.plant.params import module_params
from tecctl.plant.threenode import holding_current
from tecctl_drivers.sim import SimDriver


def _true_gain(preset: str) -> float:
    p = module_params(preset, "SN0001")
    return 1.0 / (holding_current(p, 25.5) - holding_current(p, 25.0)) * 0.5


@pytest.mark.parametrize("method", ["relay", "step"])
def test_identifies_static_gain_and_positive_gains(method: str) -> None:
    opts = {"min_time_s": 20.0} if method == "relay" else {}
    with SimDriver(preset="paper", module="SN0001") as drv:
        res = autotune(drv, method, "amigo", 25.0, **opts)
    assert res.fopdt.gain_k_per_a == pytest.approx(_true_gain("paper"), rel=0.2)
    assert res.kp > 0 and res.ki > 0 and res.kd >= 0
    assert drv.clamped_commands == 0


def test_rules_documented_forms() -> None:
    m = Fopdt(10.0, 1.0, 0.1)
    kp, ki, kd, b, _ = tuning_rule(m, "simc")
    assert kp == pytest.approx(1.0 / (10 * 0.2)) and kd == 0 and b == 0.0
    assert ki == pytest.approx(kp / 0.8)
    # SOPDT: series PID with tau_D = T2, as the parallel form (Kc = T1/(K(tc + L)) = 0.5,
    # tau_I = min(T1, 4(tc + L)) = 0.8)
    kp, ki, kd, _, tf = tuning_rule(Fopdt(10.0, 1.0, 0.1, 0.2), "simc")
    assert kp == pytest.approx(0.5 * (1 + 0.2 / 0.8)) and kp / ki == pytest.approx(1.0)
    assert kd / kp == pytest.approx(0.8 * 0.2 / 1.0) and tf == pytest.approx(0.016)
    # SIMC's tau_c never below two control periods, whatever delay the model claims
    assert tuning_rule(Fopdt(10.0, 1.0, 0.0), "simc")[0] == pytest.approx(1.0 / (10 * 0.03))
    kp, ki, kd, b, _ = tuning_rule(m, "amigo")
    assert kp == pytest.approx((0.2 + 4.5) / 10) and b == 0.0


def test_gains_roundtrip_and_closed_loop(tmp_path) -> None:
    with SimDriver(preset="paper", module="SN0001") as drv:
        res = autotune(drv, "step", "amigo", 25.0, duration_s=15.0)
    res.save(tmp_path / "g.json")
    with pytest.raises(ConfigError, match="no passing closed-loop check"):
        TuneResult.load(tmp_path / "g.json")
    back = TuneResult.load(tmp_path / "g.json", require_verified=False)
    assert back == res
    scen = Scenario("s", "", 8.0, 25.0, [(0.0, 25.0), (1.0, 26.0)])
    with SimDriver(preset="paper", module="SN0001") as drv:
        out = run_closed_loop(drv, AutotunedPid(back), scen)
    # the tuned gains settle the 1 K step fast and without ringing, and hold the plant's own
    # holding current at 26 °C afterwards (measured: 0.22 s, 4.8 mK overshoot)
    assert out.metrics["settling_s"] < 1.0
    assert out.metrics["overshoot_mk"] < 15.0
    assert abs(out.current[-200:].mean() - holding_current(module_params("paper", "SN0001"),
                                                           26.0)) < 5e-3
