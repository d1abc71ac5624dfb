"""The online supervisor: it trips on constructed failures (a wrong model, oscillation, a
runaway) before the laser leaves the window, and not on healthy runs."""

from __future__ import annotations

from dataclasses import replace

import pytest

from tecctl.control.base import Controller, Gains
from tecctl.control.controllers import PidController
from tecctl.control.loop import run_closed_loop
from tecctl.control.mpc import MpcController, mpc_estimator
from tecctl.control.scenarios import Scenario, load_scenario
from tecctl.control.supervisor import Supervisor
from tecctl.plant.params import module_params
from tecctl_drivers.sim import SimDriver


def windows(scen: Scenario) -> tuple[tuple[float, float], ...]:
    return tuple((d.start, d.start + d.duration) for d in scen.disturbances)


def run(preset: str, inner, scen: Scenario) -> tuple[Supervisor, dict]:
    sup = Supervisor(inner, disturbance_windows=windows(scen))
    with SimDriver(preset=preset, module="SN0001") as drv:
        out = run_closed_loop(drv, sup, scen)
    return sup, out.metrics


def short(name: str, duration: float) -> Scenario:
    s = load_scenario(name)
    return Scenario(s.name, "", duration, s.initial_tc, s.setpoints, s.disturbances)


@pytest.mark.parametrize(("preset", "scenario", "duration"), [
    ("paper", "step", 20.0), ("butterfly", "step", 20.0), ("paper", "disturbance", 40.0),
    ("butterfly", "tracking", 70.0)])
def test_no_trip_on_a_healthy_mpc(preset: str, scenario: str, duration: float) -> None:
    p = module_params(preset, "SN0001")
    sup, _ = run(preset, MpcController(p, mpc_estimator(p), "mpc-oracle"), short(scenario, duration))
    assert sup.events == []


def test_no_trip_on_the_slow_paper_pid() -> None:
    sup, m = run("paper", PidController(), load_scenario("disturbance"))
    assert sup.events == [] and m["peak_dev_mk"] > 100  # a big, declared disturbance


def test_trips_on_a_wrong_model_before_the_window() -> None:
    true = module_params("paper", "SN0001")
    wrong = replace(true, c_c=2 * true.c_c, c_m=2 * true.c_m, c_h=2 * true.c_h,
                    alpha_ref=-true.alpha_ref)  # and the wrong polarity: it drives away
    sup, _ = run("paper", MpcController(wrong, mpc_estimator(wrong), "mpc"), short("step", 30.0))
    assert sup.events and sup.events[0]["from"] == "mpc" and sup.events[0]["to"] == "pid"
    assert sup.events[0]["t_s"] < 6.0  # within a second of the step at 5 s


def test_trips_on_sustained_oscillation() -> None:
    sup, _ = run("butterfly", PidController(Gains(kp=40.0, ki=40.0, kd=0.0)), short("step", 30.0))
    assert sup.events and "oscillation" in sup.events[0]["reason"]


class WrongWay(Controller):
    """The paper's PID with its output sign flipped (a swapped TEC lead): it drives away."""

    name = "wrong-way"

    def __init__(self) -> None:
        super().__init__()
        self.pid = PidController()

    def reset(self, measurement: float, current: float) -> None:
        self.pid.reset(measurement, -current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        return -self.pid.update(setpoint, measurement, -current, dt)


def test_trips_on_a_runaway() -> None:
    sup, _ = run("paper", WrongWay(), short("step", 20.0))
    assert sup.events and ("runaway" in sup.events[0]["reason"]
                           or "envelope" in sup.events[0]["reason"])
