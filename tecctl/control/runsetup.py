"""What a closed-loop run needs before it starts: the resources the registry says its
controllers need (models from the fit's directory, gains, the simulator's oracle) and tuning on
the run's own driver (``-c autotuned-pid`` without gains). :func:`tecctl.api.control` and the
benchmarks call these; lines for the person at the terminal go to ``say`` (rich markup)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError

Say = Callable[[str], None]
#: ``progress(phase, fraction)`` of a tune before a run: the test's phases ("pre-roll", "relay
#: test 1/2", …), each closed-loop check ("closed-loop check, try N") and the gain search
TuneProgress = Callable[[str, float], None]
SEARCH_PHASE = "closed-loop gain search"


def _stderr(line: str) -> None:
    from rich.console import Console

    Console(stderr=True).print(line, highlight=False, soft_wrap=True)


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
                         make_driver: Any, say: Say, period_s: float = 0.01,
                         tune_progress: TuneProgress | None = None) -> Any:
    """What the registry says ``names`` need: from the model directory, ``--gains`` (on sim
    without it, a relay tune on the run's own driver and options, at the run's ``period_s``)
    and, on sim, the oracle. Gains for ``autotuned-pid`` / ``searched-pid`` verified at another
    period than ``period_s`` are a ConfigError naming the fix. ``tune_progress``: that tune's
    progress (:data:`TuneProgress`)."""
    from tecctl.control.registry import AUTO, GAINS, ORACLE, requirements
    from tecctl.control.resources import load_model_resources, noise_options

    needs = requirements(names, estimator)
    res = load_model_resources(needs, model, estimator,
                               noise_options(meas_noise_mk, q_dist, q_boost))
    if GAINS in needs:
        from tecctl.control.autotune import TuneResult

        if gains is not None:
            from tecctl.control.period import require_gains_period

            res.tuning = TuneResult.load(gains)
            for name in names:
                if name in ("autotuned-pid", "searched-pid"):
                    require_gains_period(res.tuning.period_s, period_s, name, str(gains))
        else:  # tuned (and checked) on the driver in use, simulated or not
            if simulated:
                say(f"[dim]autotuned-pid: no --gains; tuning on the run's driver "
                    f"({module or preset}) first: relay test + AMIGO, checked in closed loop[/]")
            res.tuning = tune_on_driver(make_driver(), preset if simulated else None, module,
                                        say=say, dt=period_s, progress=tune_progress)
    if AUTO in names:  # it runs mpc on a validated model, else a PID: whatever is at hand
        if model is not None and res.greybox is None:
            from tecctl.control.resources import attach_greybox
            from tecctl.surrogate.artifact import load_greybox

            try:
                attach_greybox(res, load_greybox(model))
            except ConfigError as exc:
                say(f"[dim]auto: {exc}[/]")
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
                   rule: str = "amigo", setpoint: float = 25.0, say: Say | None = None,
                   dt: float | None = None, progress: TuneProgress | None = None) -> Any:
    """Autotune on ``drv``, the driver the run uses (not yet open; opened and closed here,
    output off on every way out): the test, the closed-loop check detuning until it passes
    (VerificationFailed, exit 5, if none does) and the gain search, as ``tecctl tune``
    (:func:`~tecctl.control.tunepipe.tune_verified`). A board is driven by the test: that is
    said on stderr first. ``progress(phase, fraction)``: the test's phases, each check and the
    gain search (:data:`SEARCH_PHASE`, the fraction of its trials run)."""
    from tecctl.control.tunepipe import tune_verified

    if not getattr(drv, "simulated", False):
        (say or _stderr)(f"[yellow]autotuned-pid: running the {method} test, its closed-loop "
                         f"check and the gain search on the board "
                         f"({getattr(drv, 'name', type(drv).__name__)}) before the run[/]")
    def trials(done: int, total: int, _best: float) -> None:
        if progress is not None:
            progress(SEARCH_PHASE, done / total if total else 1.0)

    with drv:
        res = tune_verified(drv, method, rule, setpoint, dt=dt, phase_progress=progress,
                            progress=trials if progress is not None else None)
    res.test["module"] = module
    res.test["preset"] = preset
    return res
