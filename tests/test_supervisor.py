"""The online supervisor: it trips on constructed failures (a wrong model, oscillation, a
runaway) before the laser leaves the window, and not on healthy runs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tecctl.control.base import Controller, Gains
from tecctl.control.controllers import PidController
from tecctl.control.estimated import EstimatedHybridController, FilteredController, StateEstimate
from tecctl.control.loop import run_closed_loop
from tecctl.control.mpc import MpcController, mpc_estimator
from tecctl.control.scenarios import Scenario, load_scenario
from tecctl.control.supervisor import Supervisor, SupervisorLimits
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


class NisRecorder(Controller):
    """``inner`` as is, with the normalised innovation it exposes recorded every cycle."""

    def __init__(self, inner: Controller) -> None:
        super().__init__()
        self.inner, self.name = inner, inner.name
        self.nis: list[float] = []

    def reset(self, measurement: float, current: float) -> None:
        self.inner.reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        u = self.inner.update(setpoint, measurement, current, dt)
        self.last = self.inner.last
        self.nis.append(float(self.last["nis_avg"]))  # a KeyError: the watch would be blind
        return u


@pytest.mark.parametrize(("preset", "scenario", "duration"), [
    ("paper", "step", 20.0), ("butterfly", "step", 20.0), ("paper", "disturbance", 40.0),
    ("butterfly", "tracking", 70.0)])
def test_no_trip_on_a_healthy_mpc(preset: str, scenario: str, duration: float) -> None:
    """No trip, with the innovation watch live: the MPC exposes its filter's NIS, which stays
    well under the limit (the transients of a step or a declared disturbance included)."""
    p = module_params(preset, "SN0001")
    rec = NisRecorder(MpcController(p, mpc_estimator(p), "mpc-oracle"))
    sup, _ = run(preset, rec, short(scenario, duration))
    assert sup.events == []
    assert len(rec.nis) == round(duration / 0.01)
    assert max(rec.nis) < 0.25 * SupervisorLimits().nis_limit
    # a well-modelled plant in steady state: the NIS averages ≈ 1 (the filter's own spread)
    assert 0.3 < float(np.median(rec.nis)) < 3.0


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_no_trip_on_a_healthy_estimated_controller(kind: str) -> None:
    """The fixed-Q filter of ``ekf+ff+pid`` / ``ukf+ff+pid`` exposes its NIS as well (it keeps no
    average of its own: the controller's state does), ≈ 1 on the true model, and does not trip."""
    p = module_params("paper", "SN0001")
    rec = NisRecorder(EstimatedHybridController(StateEstimate(kind, p)))
    sup, _ = run("paper", rec, short("step", 20.0))
    assert sup.events == []
    assert 0.3 < float(np.median(rec.nis)) < 3.0 and max(rec.nis) < 100.0


def test_innovation_watch_trips_on_a_model_the_filter_cannot_follow() -> None:
    """A filter whose model has five times the cold node's heat capacity: its innovations blow
    up in the step (the NIS beyond the limit for the hold time, measured 1.0 s of it), and the
    innovation watch, not the envelope, trips (about a second after the step at 5 s). The PID on
    the filtered T_c keeps the loop itself within its envelope, so only the innovation shows it."""
    true = module_params("paper", "SN0001")
    wrong = replace(true, c_c=5.0 * true.c_c)
    rec = NisRecorder(FilteredController(PidController(), StateEstimate("ekf", wrong)))
    sup, _ = run("paper", rec, short("step", 20.0))
    assert max(rec.nis) > SupervisorLimits().nis_limit
    assert sup.events and "innovation" in sup.events[0]["reason"]
    assert 5.0 + SupervisorLimits().nis_hold_s <= sup.events[0]["t_s"] < 7.0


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
