"""The closed-loop acceptance check: a controller and scenario on the module itself (a driver) or
on the validated model's plant (a ``sim`` driver built from the identified parameters)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from tecctl.acceptance import ClosedLoopCheck
from tecctl.errors import ConfigError


def validated_model_driver(params: dict[str, Any], seed: int = 0) -> Any:
    """A ``sim`` driver whose plant is the identified (validated) three-node model, not the
    serial's twin."""
    from tecctl.driver import Limits, get_driver_class
    from tecctl.plant.params import PlantParams

    plant = PlantParams.from_dict(dict(params))
    return get_driver_class("sim")(limits=Limits(current_a=1.5),
                                   preset=plant, seed=seed)


def closed_loop_check(cl: ClosedLoopCheck, model_dir: str | Path, driver: Any,
                      serial: str | None, preset: str | None, plot: str | Path | None = None,
                      progress: Callable[[float], None] | None = None
                      ) -> tuple[dict[str, Any], str | None]:
    """Run ``cl.controller`` on ``cl.scenario`` against ``driver`` (not yet open: the module, or
    the validated model's ``sim``) with the models in ``model_dir``; the scored metrics (and
    the written plot's path). ``progress(fraction)``: how far through the scenario the run is
    (0 when it starts, 1 when it ends)."""
    from tecctl.control.build import build_controller
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.registry import (
        GREYBOX,
        ORACLE,
        SURROGATE_VARIANTS,
        describe_need,
        requirements,
    )
    from tecctl.control.resources import load_model_resources
    from tecctl.control.scenarios import load_scenario
    from tecctl.surrogate.artifact import find_models

    found = find_models(model_dir)
    name = cl.controller
    if name == "surrogate+pid":  # whichever surrogate the fit made, the paper's PINN first
        pick = next((k for k in ("pinn", *SURROGATE_VARIANTS) if k in found), None)
        if pick is None:
            raise ConfigError("surrogate+pid needs a surrogate model; the fit made none")
        # tecctl's hybrid (the pull onto the trajectory), what acceptance has always run: the
        # paper's <variant>+pid alone does not settle on every model a short sweep gives
        name = f"{pick}+pid+pull"
    needs = requirements([name])
    missing = {n for n in needs if n.startswith("surrogate:") and n.split(":", 1)[1] not in found}
    if missing:
        raise ConfigError(f"{cl.controller} needs {'; '.join(map(describe_need, sorted(missing)))}"
                          "; the fit made none")
    # what the model directory holds; the oracle is the twin's own module (a sim run)
    resources = load_model_resources(needs & ({GREYBOX} | {f"surrogate:{k}" for k in found}),
                                     Path(model_dir))
    if ORACLE in needs:  # the plant the run is on: only a simulated one has parameters
        if getattr(driver, "params", None) is None:
            raise ConfigError(f"{name} needs the plant's parameters; {driver.name} has none")
        resources.oracle = driver.params
    from tecctl.control.period import choose_driver_period

    # the fastest period the driver's link carries (10 ms on the simulator), as `control`'s
    # --period auto: the controller is built and run at it
    choice = choose_driver_period(driver, None, driver.name)
    resources.dt = choice.period_s
    ctrl = build_controller(name, resources)  # a need no one provided (gains): ConfigError, skipped
    scen = load_scenario(cl.scenario)
    def show(t: float, _tc: float, _u: float) -> None:
        if progress is not None:
            progress(min(max(t / scen.duration, 0.0), 1.0))

    if progress is not None:
        progress(0.0)
    with choice.apply(driver):
        res = run_closed_loop(driver, ctrl, scen, dt=choice.period_s, progress=show)
    if progress is not None:
        progress(1.0)
    keep = ("settling_s", "settling_2pct_s", "overshoot_mk", "ss_error_mk", "rmse_mk",
            "stability_mk")
    metrics: dict[str, Any] = {k: float(res.metrics[k]) for k in keep if k in res.metrics}
    on = "module" if not getattr(driver, "simulated", False) or driver.preset != "custom" \
        else "validated model"
    metrics.update(controller=name, scenario=cl.scenario, module=serial, run_on=on,
                   driver=driver.name, scored_on=res.metrics.get("scored_on"),
                   period_s=choice.period_s)
    written = None
    if plot is not None:
        from tecctl.control.plots import plot_runs

        written = str(plot_runs({name: res}, f"{scen.name} on {on} {serial or ''} "
                                f"(acceptance)", plot))
    return metrics, written
