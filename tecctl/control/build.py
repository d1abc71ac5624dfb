"""Building a registered controller with its estimator: the composition of
:mod:`tecctl.control.registry` (what a controller needs) with :mod:`tecctl.control.estimated` (the
estimator). A loop has one filter, by construction: it is built here, beside the controller,
and either handed to a controller that filters its own measurement or put in front of one that
does not (see the registry's docstring)."""

from __future__ import annotations

from tecctl.control.base import Controller
from tecctl.control.estimated import FilteredController, StateEstimate
from tecctl.control.registry import (
    AUTO,
    GREYBOX,
    ControllerResources,
    ControllerSpec,
    StateEstimator,
    check_estimator,
    describe_need,
    register,
    requirements,
    spec,
)
from tecctl.errors import ConfigError


def _missing(name: str, need: set[str]) -> ConfigError:
    how = "; ".join(describe_need(n) for n in sorted(need))
    return ConfigError(f"controller {name!r} needs {how}")


def build_controller(name: str, resources: ControllerResources) -> Controller:
    """Build ``name`` from ``resources``; a missing resource is a ConfigError naming the option.

    With ``resources.estimator`` set, the one estimator of the loop is that kind: the
    controller's own (a controller that filters) or one put in front of it (one that does not).
    """
    s = spec(name)
    kind = resources.estimator
    check_estimator(kind)
    missing = requirements([name], kind) - resources.provides()
    if missing:
        raise _missing(name, missing)
    why = resources.greybox_refusal()
    if GREYBOX in s.requires and why is not None:
        raise ConfigError(f"controller {name!r} refuses the identified model: it failed "
                          f"validation ({why}); refit with a longer or different sweep "
                          f"(`tecctl excite` + `tecctl fit`), or run `-c pid` / `-c autotuned-pid`")
    unverified = _unverified_structure(resources)
    if name == "mpc" and unverified is not None:
        raise ConfigError(f"controller 'mpc' does not run on the identified {unverified} model yet "
                          f"(its closed loop is not verified: it diverged on a sensor-lag module); "
                          f"run `-c autotuned-pid`, or the default `-c auto`, which falls back")
    if s.estimators:
        own = kind or s.estimators[0]
        if own not in s.estimators:
            raise ConfigError(f"controller {name!r} filters with its own "
                              f"{'/'.join(s.estimators)}; it does not take --estimator {kind}")
        params = resources.serving_model if s.estimator_model == GREYBOX else resources.oracle
        assert params is not None  # checked above
        state = StateEstimate(own, params, **resources.noise.merged_over(s.noise).kwargs())
        ctrl = s.build(resources, state)
        if kind is not None and f"{kind}+" not in name:  # the kind is not in the name already
            ctrl.name = f"{ctrl.name}+{kind}"
        return ctrl
    ctrl = s.build(resources, None)
    if kind is None:
        return ctrl
    serving = resources.serving_model
    assert serving is not None  # checked above
    return FilteredController(ctrl, StateEstimate(kind, serving,
                                                  **resources.noise.kwargs()))


def _unverified_structure(resources: ControllerResources) -> str | None:
    """The structure of a serving model other than the three-node network (a sensor-lagged
    network, the LTI fallback), on which the MPC's closed loop has not been verified yet."""
    from tecctl.plant.statemodel import ThreeNodeModel

    model = resources.greybox_model
    if model is None or isinstance(model, ThreeNodeModel):
        return None
    return str(model.structure)


def choose_auto(resources: ControllerResources) -> tuple[str, str | None]:
    """What ``auto`` runs, the first that holds:

    1. ``mpc``, when the identified model validated, is a three-node network, and the MPC
       passed its check on that model (:func:`~tecctl.control.twincheck.mpc_twin_check`:
       settles, overshoot <= 10 mK);
    2. ``searched-pid``, when the gains carry a verified closed-loop search;
    3. ``autotuned-pid``, with verified gains;
    4. the paper's ``pid``.

    Returns (controller, why the ones before it were passed over; None for ``mpc``)."""
    if resources.greybox is None:
        why = "no identified model (--model DIR from `tecctl fit`)"
    elif not resources.greybox_validated:
        why = f"the identified model failed validation ({resources.greybox_refusal()})"
    elif (unverified := _unverified_structure(resources)) is not None:
        why = f"the identified model is {unverified}, on which mpc is not yet verified"
    else:
        from tecctl.control.twincheck import mpc_twin_check

        check = mpc_twin_check(resources, lambda: build_controller("mpc", resources))
        if check["passed"]:
            return "mpc", None
        why = f"mpc failed its check on the identified model ({'; '.join(check['failures'])})"
    from tecctl.control.period import no_verified_controller, pid_covers, same_period

    tuning = resources.tuning
    if tuning is not None and not same_period(tuning.period_s, resources.dt):
        # a controller whose check does not cover the run's period is never auto's pick
        why = (f"{why}; the gains were verified at {1e3 * tuning.period_s:g} ms, not this "
               f"run's {1e3 * resources.dt:g} ms")
        tuning = None
    if tuning is not None and tuning.searched is not None and tuning.searched.verified:
        return "searched-pid", why
    if tuning is not None:
        return "autotuned-pid", why
    if not pid_covers(resources.dt):
        raise no_verified_controller(resources.dt, why)
    return "pid", why


def _build_auto(resources: ControllerResources, state: StateEstimator | None) -> Controller:
    name, _ = choose_auto(resources)
    return build_controller(name, resources)


register(ControllerSpec(AUTO, frozenset(), _build_auto,
                        "the default: mpc on a validated model where it passes its check on "
                        "that model, else searched-pid / autotuned-pid (with gains) or the "
                        "paper's pid, saying so"))
