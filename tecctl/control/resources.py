"""Loading what controllers need from a ``tecctl fit`` model directory.

The registry says what a set of controllers needs (:func:`tecctl.control.registry.requirements`);
:func:`load_model_resources` loads exactly that (the surrogates by variant, the identified
three-node model) into a :class:`~tecctl.control.registry.ControllerResources`. The gains of
``autotuned-pid`` and the oracle parameters of ``mpc-oracle`` depend on the driver, so the caller
(the command layer, which owns drivers) fills them in.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from tecctl.control.registry import (
    GREYBOX,
    ControllerResources,
    NoiseOptions,
    check_estimator,
    describe_need,
)
from tecctl.errors import ConfigError


def noise_options(meas_noise_mk: float | None = None, q_dist: float | None = None,
                  q_boost: float | None = None) -> NoiseOptions:
    """``--meas-noise-mk/--q-dist/--q-boost`` as estimator settings; bad values: ConfigError."""
    if meas_noise_mk is not None and not meas_noise_mk > 0:
        raise ConfigError("--meas-noise-mk must be > 0")
    if q_dist is not None and not q_dist >= 0:
        raise ConfigError("--q-dist must be >= 0")
    if q_boost is not None and not q_boost >= 1:
        raise ConfigError("--q-boost must be >= 1 (1 = a fixed process noise)")
    return NoiseOptions(None if meas_noise_mk is None else 1e-3 * meas_noise_mk, q_dist, q_boost)


def load_surrogates(model: Path, variants: Iterable[str]) -> dict[str, Any]:
    """The predictors of ``variants`` from ``model`` (a single artifact or a ``--model both``
    directory holding ``<variant>/``)."""
    from tecctl.surrogate.infer import load_predictor

    out: dict[str, Any] = {}
    for key in sorted(variants):
        for c in (model / key, model):
            if (c / "meta.json").is_file():
                p = load_predictor(c)
                if p.variant == key:
                    out[key] = p
                    break
        if key not in out:
            raise ConfigError(f"no {key.upper()} model found in {model} (looked in {model}/{key} "
                              f"and {model}); fit one with `tecctl fit … --model both`")
    return out


def load_model_resources(needs: set[str], model: Path | None, estimator: str | None = None,
                         noise: NoiseOptions | None = None, dt: float = 0.01
                         ) -> ControllerResources:
    """The resources in ``needs`` that a model directory provides (``surrogate:*``,
    ``greybox``); the others are left for the caller."""
    check_estimator(estimator)
    from_model = sorted(n for n in needs if n == GREYBOX or n.startswith("surrogate:"))
    res = ControllerResources(estimator=estimator, noise=noise or NoiseOptions(), dt=dt)
    if not from_model:
        return res
    if model is None:
        raise ConfigError(f"these controllers need --model DIR: {'; '.join(map(describe_need, from_model))}"
                          " (the paper's `-c pid` needs none)")
    variants = [n.split(":", 1)[1] for n in from_model if n.startswith("surrogate:")]
    res.surrogates = load_surrogates(model, variants) if variants else {}
    if GREYBOX in needs:
        from tecctl.surrogate.artifact import load_greybox

        attach_greybox(res, load_greybox(model))
    return res


def attach_greybox(res: ControllerResources, found: Any) -> None:
    """Put a stored identification (a :class:`~tecctl.estimate.greybox.GreyBoxResult`) into
    ``res``: its three-node parameters, the model that serves (what validated: three-node,
    sensor-lagged or LTI) and its verdict; a malformed serving model is a ConfigError."""
    res.greybox, res.greybox_validation = found.params, dict(found.validation)
    try:
        res.greybox_model = found.state_model() if found.model else None
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"malformed serving model in the greybox entry ({exc})") from None
