"""The controller registry: every controller's name, what it needs, and how it is built.

Each module that defines a controller registers its :class:`ControllerSpec` when it is imported
(:func:`register`). The registry knows only which module defines which name (:data:`_MODULES`,
as python-can's ``can/interfaces/__init__.py`` does for its buses) and imports that module the
first time the name is asked for, so ``import tecctl.control.registry`` pulls in neither numpy
nor scipy nor torch, and the base module :mod:`tecctl.control.controllers` never imports the
modules built on it.

What a controller needs is declared, not guessed from its name (``spec(name).requires``):

- ``surrogate:<variant>``  a ``tecctl fit`` surrogate of that variant (``--model DIR``)
- ``greybox``              the identified three-node model in the fit's output (``--model DIR``)
- ``gains``                an autotune result (``--gains FILE`` from ``tecctl tune``)
- ``oracle``               the simulated module's true parameters (``--driver sim`` only)

Estimators are never built inside a controller. A controller that filters its measurement
itself (``mpc``, ``ukf+ff+pid``, …) declares the estimator kinds it accepts
(:attr:`ControllerSpec.estimators`, its own first); :func:`tecctl.control.build.build_controller`
builds that one estimator beside it from :attr:`ControllerResources.greybox` and hands it over. ``--estimator
KIND`` (:attr:`ControllerResources.estimator`) then *replaces* that controller's own filter (``-c
mpc --estimator ukf`` is an MPC on a UKF instead of its EKF, labelled ``mpc+ukf``) or is refused
when the controller cannot take it (``ukf+ff+pid --estimator ekf``); it never adds a second
filter in front of one. A controller without an estimator of its own is put on the estimator's
filtered Tc instead (``pid+ukf``). One filter per loop, by construction.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from tecctl.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

    from tecctl.control.base import Controller, Gains
    from tecctl.control.tuning import TuneResult
    from tecctl.plant.params import PlantParams
    from tecctl.plant.statemodel import StateModel

#: surrogate variants of ``tecctl fit`` (tecctl.surrogate.features.VARIANTS and
#: tecctl.surrogate.efficient.EFFICIENT_VARIANTS; a test keeps the two in step), each of which
#: feeds the hybrid controller ``<variant>+pid``
SURROGATE_VARIANTS = ("pinn", "nn", "physfeat", "arxk", "arx", "ridge")
#: estimator kinds (tecctl.estimate.kalman)
ESTIMATORS = ("ukf", "ekf")

GREYBOX, GAINS, ORACLE = "greybox", "gains", "oracle"
#: the default controller: ``mpc`` on a validated model, else a robust PID (tecctl.control.build)
AUTO = "auto"


def surrogate_need(variant: str) -> str:
    """The requirement ``surrogate:<variant>``."""
    return f"surrogate:{variant}"


# name -> the module that defines (and registers) it; imported on first use
_MODULES: dict[str, str] = {
    "pid": "tecctl.control.controllers",
    "is-pid": "tecctl.control.controllers",
    **{f"{v}+pid": "tecctl.control.hybrid" for v in SURROGATE_VARIANTS},
    **{f"{v}+pid+pull": "tecctl.control.hybrid" for v in SURROGATE_VARIANTS},
    "ukf+ff+pid": "tecctl.control.estimated",
    "ekf+ff+pid": "tecctl.control.estimated",
    "autotuned-pid": "tecctl.control.autotune",
    "searched-pid": "tecctl.control.gainsearch",
    "mpc": "tecctl.control.mpc",
    "mpc-oracle": "tecctl.control.mpc",
    AUTO: "tecctl.control.build",
}

# what each requirement asks of the user, for the one-line error
_HOW = {
    GREYBOX: "the identified three-node model: --model DIR from a `tecctl fit` run without "
             "--no-greybox",
    GAINS: "gains: --gains FILE from `tecctl tune`",
    ORACLE: "the simulator's true module parameters: --driver sim only",
}


def describe_need(need: str) -> str:
    """What ``need`` asks of the user (the option that provides it)."""
    if need.startswith("surrogate:"):
        v = need.split(":", 1)[1]
        return (f"a {v.upper()} surrogate: --model DIR from `tecctl fit` (e.g. `--model both`) "
                f"holding {v}/")
    return _HOW.get(need, need)


@dataclass(frozen=True)
class NoiseOptions:
    """Estimator noise settings; None keeps the estimator's (or the controller's) default."""

    meas_std_k: float | None = None
    q_dist_w: float | None = None
    q_boost: float | None = None

    def merged_over(self, defaults: NoiseOptions) -> NoiseOptions:
        """These settings, with ``defaults`` where unset."""
        return NoiseOptions(*(a if a is not None else b for a, b in (
            (self.meas_std_k, defaults.meas_std_k), (self.q_dist_w, defaults.q_dist_w),
            (self.q_boost, defaults.q_boost))))

    def kwargs(self) -> dict[str, float]:
        """The set values as keyword arguments of :func:`tecctl.estimate.kalman.make_estimator`."""
        return {k: v for k, v in (("meas_std_k", self.meas_std_k), ("q_dist_w", self.q_dist_w),
                                  ("q_boost", self.q_boost)) if v is not None}


@dataclass
class ControllerResources:
    """Everything a controller may be built from; :attr:`ControllerSpec.requires` says which
    fields a given controller needs.

    :param surrogates: ``tecctl fit`` predictors by variant (``"pinn"``, ``"nn"``, …).
    :param greybox: the identified three-node parameters (the best physical fit).
    :param greybox_model: the model that validated and serves the MPC and every estimator
        (:meth:`tecctl.estimate.greybox.GreyBoxResult.state_model`: three-node, sensor-lagged or
        LTI); None: :attr:`greybox` serves (parameters handed in directly, an old artifact).
    :param greybox_validation: its validation verdict (``GreyBoxResult.validation``) when it
        came from a ``tecctl fit`` artifact ({} for one written before verdicts existed: not
        validated); None for parameters handed in directly (a test, a benchmark), trusted.
    :param tuning: the autotune result of ``autotuned-pid``.
    :param oracle: the simulated module's true parameters (``mpc-oracle``).
    :param estimator: ``--estimator``: the kind to filter with (see the module docstring).
    :param noise: estimator noise settings over each controller's own defaults.
    :param gains: PID gains of ``pid``, ``is-pid`` and the hybrids (default: the paper's).
    :param dt: control period (s).
    :param overshoot_mk: the MPC's overshoot limit (see :class:`tecctl.control.mpc.MpcController`).
    """

    surrogates: dict[str, Any] = field(default_factory=dict)
    greybox: PlantParams | None = None
    greybox_model: StateModel | None = None
    greybox_validation: dict[str, Any] | None = None
    tuning: TuneResult | None = None
    oracle: PlantParams | None = None
    estimator: str | None = None
    noise: NoiseOptions = field(default_factory=NoiseOptions)
    gains: Gains | None = None
    dt: float = 0.01
    #: ``--overshoot-mk``: the MPC's overshoot constraint (mK); None: unconstrained
    overshoot_mk: float | None = None
    #: the MPC's check on its model (:func:`tecctl.control.twincheck.mpc_twin_check`), once run
    mpc_check: dict[str, Any] | None = None

    @property
    def greybox_validated(self) -> bool:
        """Whether a model-based controller may plan with :attr:`greybox`."""
        return self.greybox is not None and (
            self.greybox_validation is None or bool(self.greybox_validation.get("ok", False)))

    def greybox_refusal(self) -> str | None:
        """Why :attr:`greybox` fails validation (None when it does not)."""
        if self.greybox is None or self.greybox_validated:
            return None
        assert self.greybox_validation is not None
        return str(self.greybox_validation.get(
            "reason", "no validation verdict (a model fitted before verdicts existed)"))

    @property
    def serving_model(self) -> PlantParams | StateModel | None:
        """What the model-based controllers and the estimators run on: :attr:`greybox_model`,
        else :attr:`greybox` (a PlantParams: the three-node path, unchanged)."""
        return self.greybox_model if self.greybox_model is not None else self.greybox

    def provides(self) -> set[str]:
        """The requirements these resources meet."""
        have = {surrogate_need(v) for v in self.surrogates}
        have |= {n for n, v in ((GREYBOX, self.greybox), (GAINS, self.tuning),
                                (ORACLE, self.oracle)) if v is not None}
        return have


class StateEstimator(Protocol):
    """What a controller that filters its own measurement is handed: a state estimate over a
    three-node model (:class:`tecctl.control.estimated.StateEstimate`), reset at the loop's
    start and stepped once per cycle by that controller, its only user."""

    kind: str
    params: PlantParams | StateModel

    @property
    def x(self) -> np.ndarray:
        """The posterior: the model's n states (Tc, Tm, Th on the three-node model), then q_dist
        (W), shape (n + 1,)."""

    def reset(self, measurement: float, current: float) -> None: ...

    def step(self, measurement: float, current: float, dt: float) -> float:
        """Filter this cycle's measurement; returns the filtered Tc."""

    def diagnostics(self) -> dict[str, float]: ...


#: builds a controller from its resources and, for a controller that filters its own
#: measurement, the estimator built for it (None otherwise)
Builder = Callable[["ControllerResources", "StateEstimator | None"], "Controller"]


@dataclass(frozen=True)
class ControllerSpec:
    """One registered controller.

    :param requires: what :func:`build_controller` checks the resources for (see the module
        docstring for the vocabulary).
    :param estimators: the estimator kinds a controller that filters its own measurement
        accepts, its default first; empty for one that takes the measurement as it is.
    :param estimator_model: which parameters its estimator filters with: ``greybox`` (the
        identified model) or ``oracle`` (``mpc-oracle``).
    :param noise: its estimator's noise defaults (under :attr:`ControllerResources.noise`).
    """

    name: str
    requires: frozenset[str]
    build: Builder
    description: str
    estimators: tuple[str, ...] = ()
    estimator_model: str = GREYBOX
    noise: NoiseOptions = NoiseOptions()


_SPECS: dict[str, ControllerSpec] = {}


def register(spec: ControllerSpec) -> ControllerSpec:
    """Called by the defining module at import; the name must be in :data:`_MODULES`."""
    if _MODULES.get(spec.name) is None:
        raise ValueError(f"controller {spec.name!r} is not in the registry's module table")
    _SPECS[spec.name] = spec
    return spec


def available_controllers() -> tuple[str, ...]:
    """Every controller name, without importing any controller module."""
    return tuple(_MODULES)


def spec(name: str) -> ControllerSpec:
    """The spec of ``name`` (imports its module on first use); unknown names: ConfigError."""
    if name not in _SPECS:
        module = _MODULES.get(name)
        if module is None:
            raise ConfigError(f"unknown controller {name!r}; choose from "
                              f"{', '.join(available_controllers())}")
        importlib.import_module(module)
        if name not in _SPECS:  # a defining module that forgot to register: a bug, not input
            raise RuntimeError(f"{module} does not register controller {name!r}")
    return _SPECS[name]


def requirements(names: Iterable[str], estimator: str | None = None) -> set[str]:
    """What running ``names`` (with ``--estimator``) needs: their declared requirements, and the
    identified model for any estimator."""
    need: set[str] = set()
    for n in names:
        s = spec(n)
        need |= s.requires
        if estimator is not None or s.estimators:
            need.add(s.estimator_model)
    return need


def check_estimator(kind: str | None) -> None:
    if kind is not None and kind not in ESTIMATORS:
        raise ConfigError(f"--estimator {kind!r}: choose one of {', '.join(ESTIMATORS)}")
