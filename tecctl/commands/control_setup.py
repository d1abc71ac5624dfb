"""What a ``tecctl control`` run needs before it starts, in the command layer: the resources the
registry says its controllers need (models from the fit's directory, gains, the simulator's
oracle) and tuning on the run's own driver (``-c autotuned-pid`` without ``--gains``), which
builds and drives a board and so belongs to the CLI edge, not the library; and the metrics
table it prints."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from rich.table import Table

from tecctl.commands.common import err_console
from tecctl.errors import ConfigError


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.2f}"
    return str(v)


def metrics_table(title: str, rows: dict[str, dict[str, Any]]) -> Table:
    from tecctl.control.metrics import METRIC_COLUMNS

    cols = [*METRIC_COLUMNS, ("compute_p50_ms", "Compute p50 (ms)")]
    present = [(k, h) for k, h in cols if any(k in r for r in rows.values())]
    t = Table(title=title)
    t.add_column("controller")
    # a --compare row that could not run says why instead of its metrics
    failures = any(r.get("status", "ok") != "ok" for r in rows.values())
    if failures:
        t.add_column("status")
    for _, h in present:
        t.add_column(h, justify="right")
    for name, r in rows.items():
        status = [f"failed: {r.get('reason', '')}" if r.get("status", "ok") != "ok" else "ok"]
        t.add_row(name, *(status if failures else []),
                  *(_fmt(r.get(k, float("nan"))) for k, _ in present))
    return t


def estimator_json(resources: Any) -> dict[str, Any]:
    """The estimator settings of a run that used one (the ``--json`` "estimator" entry)."""
    if resources.greybox is None:
        return {}
    return {"estimator": resources.noise.kwargs()}


def check_model_needs(names: list[str], model: Path | None, estimator: str | None) -> None:
    """Without ``--model``, a single controller that needs a fitted model is the ConfigError of
    :func:`~tecctl.control.resources.load_model_resources` — raised before any driver is opened.
    (A ``--compare`` keeps going: its rows fail one by one.)"""
    from tecctl.control.registry import requirements
    from tecctl.control.resources import load_model_resources

    if model is None and len(names) == 1:
        load_model_resources(requirements(names, estimator), None, estimator)


def controller_resources(names: list[str], model: Path | None, estimator: str | None,
                         meas_noise_mk: float, q_dist: float | None, q_boost: float | None,
                         gains: Path | None, simulated: bool, preset: str, module: str | None,
                         make_driver: Any) -> Any:
    """What the registry says ``names`` need: from the model directory, ``--gains`` (on sim
    without it, a relay tune on the run's own driver and options) and, on sim, the oracle."""
    from tecctl.control.registry import AUTO, GAINS, ORACLE, requirements
    from tecctl.control.resources import load_model_resources, noise_options

    needs = requirements(names, estimator)
    res = load_model_resources(needs, model, estimator,
                               noise_options(meas_noise_mk, q_dist, q_boost))
    if GAINS in needs:
        from tecctl.control.autotune import TuneResult

        if gains is not None:
            res.tuning = TuneResult.load(gains)
        else:  # tuned (and checked) on the driver in use, simulated or not
            if simulated:
                err_console.print(f"[dim]autotuned-pid: no --gains; tuning on the run's driver "
                                  f"({module or preset}) first: relay test + AMIGO, checked in "
                                  f"closed loop[/]")
            res.tuning = tune_on_driver(make_driver(), preset if simulated else None, module)
    if AUTO in names:  # it runs mpc on a validated model, else a PID: whatever is at hand
        if model is not None and res.greybox is None:
            from tecctl.control.resources import attach_greybox
            from tecctl.surrogate.artifact import load_greybox

            try:
                attach_greybox(res, load_greybox(model))
            except ConfigError as exc:
                err_console.print(f"[dim]auto: {exc}[/]", highlight=False)
        if gains is not None and res.tuning is None:
            from tecctl.control.autotune import TuneResult

            res.tuning = TuneResult.load(gains)
    if ORACLE in needs:
        if not simulated:
            raise ConfigError("mpc-oracle uses the simulator's true module parameters; sim only")
        from tecctl.plant.params import module_params

        res.oracle = module_params(preset, module)
    return res


def tune_on_driver(drv: Any, preset: str | None, module: str | None, method: str = "relay",
                   rule: str = "amigo", setpoint: float = 25.0) -> Any:
    """Autotune on ``drv``, the driver the run uses (not yet open; opened and closed here,
    output off on every way out): the test, the closed-loop check detuning until it passes
    (VerificationFailed, exit 5, if none does) and the gain search, as ``tecctl tune``
    (:func:`~tecctl.control.tunepipe.tune_verified`). A board is driven by the test: that is
    said on stderr first."""
    from tecctl.control.tunepipe import tune_verified

    if not getattr(drv, "simulated", False):
        err_console.print(f"[yellow]autotuned-pid: running the {method} test, its closed-loop "
                          f"check and the gain search on the board "
                          f"({getattr(drv, 'name', type(drv).__name__)}) before the run[/]")
    with drv:
        res = tune_verified(drv, method, rule, setpoint)
    res.test["module"] = module
    res.test["preset"] = preset
    return res
