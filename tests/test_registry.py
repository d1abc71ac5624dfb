"""The controller registry: declared needs, typed resources, one estimator per loop, and the
PlantControls a scenario requires."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.control import registry
from tecctl.control.build import build_controller, choose_auto
from tecctl.control.controllers import PidController
from tecctl.control.estimated import EstimatedHybridController, FilteredController
from tecctl.control.loop import run_closed_loop
from tecctl.control.mpc import MpcController
from tecctl.control.plantcontrols import PlantControls
from tecctl.control.registry import (
    ControllerResources,
    available_controllers,
    describe_need,
    requirements,
    spec,
)
from tecctl.control.scenarios import Disturbance, Scenario, load_scenario
from tecctl.control.tuning import Fopdt, TuneResult, Verification, VerifyTry
from tecctl.errors import ConfigError
from tecctl.plant.params import module_params
from tecctl_drivers.base import Driver, Sample
from tecctl_drivers.sim import SimDriver

runner = CliRunner()
P = module_params("paper", "SN0001")


class FakeSurrogate:
    """A predictor with the surrogate interface: the one-node-like rate a + b·u (K/s)."""

    lag_s = 0.5
    u_mode = "point"
    def __init__(self, variant: str) -> None:
        self.variant = variant
        self.meta: dict[str, Any] = {"target_stencil": "forward"}

    def dtdt(self, *, t: Any, T: Any, u: Any, T_lag1: Any, u_lag1: Any, T_lag2: Any,
             u_lag2: Any) -> np.ndarray:
        return np.asarray(2.0 * np.asarray(u) - 0.1 * (np.asarray(T) - 25.0))


def full_resources(**kw: Any) -> ControllerResources:
    tuning = TuneResult("relay", "amigo", 2.0, 1.0, 0.1, 1.0, 0.01, 0.3, Fopdt(5.0, 1.0, 0.05))
    # a searched result whose check passed (what `tecctl tune` stores for searched-pid)
    check = Verification("sim", 25.0, 2.0, 20.0, {}, [VerifyTry(3.0, 9.0, 0.1, 0.2, 1.0, {}, [])])
    tuning.searched = dataclasses.replace(tuning, rule="2dof-search", kp=3.0, ki=9.0,
                                          prefilter_s=0.2, verification=check)
    return ControllerResources(
        surrogates={v: FakeSurrogate(v) for v in registry.SURROGATE_VARIANTS}, greybox=P,
        tuning=tuning, oracle=P, **kw)


def test_surrogate_variants_are_those_tecctl_fit_makes() -> None:
    from tecctl.surrogate.efficient import EFFICIENT_VARIANTS
    from tecctl.surrogate.features import VARIANTS

    assert set(registry.SURROGATE_VARIANTS) == set(VARIANTS) | set(EFFICIENT_VARIANTS)
    for v in registry.SURROGATE_VARIANTS:
        assert f"{v}+pid" in available_controllers()
        assert spec(f"{v}+pid").requires == {f"surrogate:{v}"}


@pytest.mark.parametrize("name", available_controllers())
def test_every_name_builds_from_its_declared_needs_and_only_those(name: str) -> None:
    s = spec(name)
    assert s.name == name and s.description
    full = full_resources()
    ctrl = build_controller(name, full)
    assert ctrl.name == (choose_auto(full)[0] if name == registry.AUTO else name)
    ctrl.reset(25.0, 0.1)
    u = ctrl.update(25.5, 25.0, 0.1, 0.01)
    assert np.isfinite(u) and abs(u) <= 1.5
    # each declared need is really needed: without it, a ConfigError naming the option
    for need in requirements([name]):
        partial = full_resources()
        if need.startswith("surrogate:"):
            partial.surrogates.pop(need.split(":", 1)[1])
        else:
            setattr(partial, {"greybox": "greybox", "gains": "tuning", "oracle": "oracle"}[need],
                    None)
        with pytest.raises(ConfigError) as exc:
            build_controller(name, partial)
        assert describe_need(need) in str(exc.value)
        assert ("--model" in str(exc.value) or "--gains" in str(exc.value)
                or "--driver sim" in str(exc.value))


def test_registry_import_is_light_and_lazy() -> None:
    code = ("import sys; import tecctl.control.registry as r; n = r.available_controllers(); "
            "bad = [m for m in ('numpy', 'scipy', 'torch', 'tecctl.control.mpc', "
            "'tecctl.control.controllers') if m in sys.modules]; print(len(n), bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert int(out[0]) == len(available_controllers()) and out[1] == "[]"


def test_unknown_name_and_unregistered_module_entry() -> None:
    with pytest.raises(ConfigError, match="unknown controller 'fuzzy'; choose from pid"):
        spec("fuzzy")
    with pytest.raises(ValueError, match="not in the registry's module table"):
        registry.register(registry.ControllerSpec("fuzzy", frozenset(), lambda r, s: PidController(),
                                                  "x"))


def test_mpc_with_ukf_is_one_ukf_never_a_filter_in_front() -> None:
    """The double filter of old (`-c mpc --estimator ukf` ran a UKF feeding the MPC's EKF) is
    impossible: the MPC is given the UKF as its own estimator."""
    ctrl = build_controller("mpc", ControllerResources(greybox=P, estimator="ukf"))
    assert isinstance(ctrl, MpcController) and ctrl.name == "mpc+ukf"
    assert ctrl.state.kind == "ukf"
    plain = build_controller("mpc", ControllerResources(greybox=P))
    assert isinstance(plain, MpcController) and plain.state.kind == "ekf"
    assert plain.state.est.q_boost == 100.0  # the MPC's own noise defaults
    # a controller that does not filter is put on the estimator instead
    pid = build_controller("pid", ControllerResources(greybox=P, estimator="ukf"))
    assert isinstance(pid, FilteredController) and isinstance(pid.inner, PidController)
    est = build_controller("ekf+ff+pid", ControllerResources(greybox=P, estimator="ekf"))
    assert isinstance(est, EstimatedHybridController)
    with pytest.raises(ConfigError, match="--estimator 'kf'"):
        build_controller("pid", ControllerResources(greybox=P, estimator="kf"))


def test_mpc_on_its_ukf_runs_the_loop_with_one_filter() -> None:
    scen = Scenario("s", "", 4.0, 25.0, [(0.0, 25.0), (0.5, 26.0)])
    ctrl = build_controller("mpc", ControllerResources(greybox=P, estimator="ukf"))
    steps = []
    assert isinstance(ctrl, MpcController)
    inner_step = ctrl.state.step

    def counted(*a: float) -> float:
        steps.append(1)
        return inner_step(*a)

    ctrl.state.step = counted  # type: ignore[method-assign]
    with SimDriver(preset="paper", module="SN0001") as drv:
        res = run_closed_loop(drv, ctrl, scen)
    assert len(steps) == len(res.t)  # one filter step per cycle
    assert res.metrics["settling_s"] < 0.3  # measured 0.10 s (as on its EKF)


def test_cli_asks_the_registry_what_is_needed(tmp_path: Path) -> None:
    # `requires` is what the CLI checks: pid needs nothing, mpc the grey-box model
    res = runner.invoke(app, ["control", "-c", "pid", "--scenario", str(short_step(tmp_path)),
                              "--json"])
    assert res.exit_code == 0, res.output
    for name, option in (("mpc", "--model"), ("physfeat+pid", "--model"),
                         ("ridge+pid", "--model")):
        res = runner.invoke(app, ["control", "-c", name, "--driver", "mecom", "--port",
                                  "/dev/null-none"])
        assert res.exit_code == 2 and res.stderr.startswith("error:"), res.output
        assert option in res.stderr and "Traceback" not in res.output
    # autotuned-pid without --gains tunes on the driver in use, a board too, after the board's
    # commissioning check: here the board's port does not open, a driver error
    res = runner.invoke(app, ["control", "-c", "autotuned-pid", "--driver", "mecom", "--port",
                              "/dev/null-none"])
    assert res.exit_code == 3 and "Traceback" not in res.output, res.output
    assert res.stderr.startswith("error:") and "/dev/null-none" in res.stderr
    # skipping the check, the tune says first that it drives the board
    res = runner.invoke(app, ["control", "-c", "autotuned-pid", "--driver", "mecom", "--port",
                              "/dev/null-none", "--no-check"])
    assert res.exit_code == 3 and "Traceback" not in res.output, res.output
    assert "on the board (mecom)" in res.stderr and "error:" in res.stderr


def short_step(tmp_path: Path) -> Path:
    p = tmp_path / "s.toml"
    p.write_text('name = "s"\nduration = 1.0\nsetpoints = [[0.0, 25.0], [0.2, 25.5]]\n')
    return p


class BareBoard(Driver):
    """A minimal driver without PlantControls: a fixed reading."""

    name = "bare"

    def _open_device(self) -> None: ...

    def _close_device(self) -> None: ...

    def _set_output(self, on: bool) -> None:
        if on:
            self.was_enabled = True

    def _set_current(self, amps: float) -> None: ...

    def _read(self) -> Sample:
        return Sample(t=self.clock.now(), tc=25.0, current=0.0)


def test_plant_controls_match_the_simulator_and_not_a_board() -> None:
    assert isinstance(SimDriver(preset="paper"), PlantControls)
    assert not isinstance(BareBoard(), PlantControls)


@pytest.mark.parametrize("kind", ["heat_load", "ambient"])
def test_plant_disturbance_on_a_driver_without_it_is_refused_before_running(kind: str) -> None:
    drv = BareBoard()
    scen = Scenario("hl", "", 1.0, 25.0, [(0.0, 25.0)], [Disturbance(kind, 0.2, 0.5, 0.1)])
    with pytest.raises(ConfigError, match=f"changes the {kind}.*driver 'bare' cannot"), drv:
        run_closed_loop(drv, PidController(), scen)
    assert not drv.output_enabled and not hasattr(drv, "was_enabled")  # nothing ran


def test_cli_refuses_a_heat_load_scenario_on_a_board() -> None:
    res = runner.invoke(app, ["control", "-c", "pid", "--scenario", "laser-bias-step",
                              "--driver", "mecom", "--port", "/dev/null-none"])
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith("error: scenario") and "heat_load" in res.stderr


def test_heat_load_scenario_is_applied_on_the_simulator() -> None:
    """The disturbance really reaches the plant (the loop sees a deviation), not skipped."""
    scen = load_scenario("laser-bias-step")
    short = Scenario("hl", "", 4.0, scen.initial_tc, [(0.0, scen.initial_tc)],
                     [Disturbance("heat_load", 1.0, 2.0, 0.3)])
    with SimDriver(preset="paper", module="SN0001") as drv:
        res = run_closed_loop(drv, PidController(), short)
    assert res.metrics["peak_dev_mk"] > 5.0
