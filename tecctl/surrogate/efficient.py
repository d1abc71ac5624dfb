"""Data-efficient surrogates of dT/dt beyond the paper (numpy only, closed-form fits).

The three-node plant sampled every Δ = 0.5 s is, to first order, a third-order linear system;
its exact discrete model is an ARX(3) map from (T(t), T(t−Δ), T(t−2Δ), u(t), u(t−Δ), u(t−2Δ)) to
T(t+Δ), and the central-difference target (T(t+Δ) − T(t−Δ)) / 2Δ is linear in T(t+Δ) given the
input T(t−Δ). The lagged inputs of the paper therefore already *are* the regressors of the
exact linear model; what remains is the Joule heat ½ R I² (quadratic in u) and small
temperature-dependent terms. Hence three models, all fitted on a budget's rows only:

``arx``
    dT/dt = w · φ(x), φ = [1, T−Ta, T_lag1−Ta, T_lag2−Ta, u, u_lag1, u_lag2, u²] — 8 coefficients,
    ridge with its λ chosen by generalised cross-validation (GCV) on the budget.
``ridge``
    the same on the paper's physical features and their lagged counterparts (14 regressors:
    + u_lag1², u_lag2², u·(T−Ta) and its two lags, (T−Ta)²), the "sparse/ridge regression of
    dT/dt on physical features" baseline.
``arxk`` (the default of ``tecctl fit``)
    ``arx`` plus a minimal nonparametric correction: kernel ridge regression (RBF kernel on the
    z-scored [T, T_lag1, T_lag2, u, u_lag1, u_lag2]) on the ARX residual, its length scale and
    ridge λ chosen by leave-one-out error on the budget (closed form). Budgets above
    ``MAX_CENTERS`` rows use a subset-of-regressors approximation on ``MAX_CENTERS`` seeded
    centres drawn from the budget. The correction is minimal by construction: the ARX part
    explains all that a linear-in-physics model can, the kernel only what is left (APHYNITY's
    idea, with the penalty being the kernel ridge's RKHS norm).

No monitor rows are carved out (nothing is early-stopped); hyper-parameters come from GCV/LOO on
the budget rows, and nothing sees the validation set. The artifact is the repo's: a directory with
``model.safetensors`` (float64 arrays: ``base.coef``, and for ``arxk`` ``kernel.centers``,
``kernel.alpha``) and ``meta.json`` (format ``tecctl-surrogate/1``; variant, feature lists,
normalisation, hyper-parameters, budget, metrics). Nothing is pickled.

This module is the public face; the work is split by responsibility:

* :mod:`.efficient_model` — the model math and numpy inference (:class:`EfficientModel`)
* :mod:`.efficient_fit` — the closed-form fits (:func:`fit_efficient`, :func:`fit_model`)
* :mod:`.artifact` — the one save / load of every model kind; :mod:`.schema` — the format
* :mod:`.plots` — the figures (:func:`~tecctl.surrogate.plots.efficient_plots`)

Nothing inside :mod:`tecctl.surrogate` imports this module (so it may import them all).
"""


from __future__ import annotations

from pathlib import Path
from typing import Any

from tecctl.surrogate.artifact import is_efficient_dir, load_artifact, save_model
from tecctl.surrogate.efficient_fit import (
    BASE_LAMBDAS,
    DEFAULT_VARIANT,
    JITTER,
    KERNEL_LAMBDAS,
    LENGTH_SCALES,
    MAX_CENTERS,
    EfficientFitResult,
    fit_efficient,
    fit_model,
)
from tecctl.surrogate.efficient_model import EfficientModel, base_matrix, kernel_matrix
from tecctl.surrogate.features import Dataset
from tecctl.surrogate.schema import BASE_FEATURES, EFFICIENT_VARIANTS, KERNEL_INPUTS

__all__ = ["BASE_FEATURES", "BASE_LAMBDAS", "DEFAULT_VARIANT", "EFFICIENT_VARIANTS", "JITTER",
           "KERNEL_INPUTS", "KERNEL_LAMBDAS", "LENGTH_SCALES", "MAX_CENTERS", "EfficientFitResult",
           "EfficientModel", "base_matrix", "fit_and_save", "fit_efficient", "fit_model",
           "fit_summary_row", "is_efficient_dir", "kernel_matrix", "load_efficient",
           "save_efficient"]


def save_efficient(result: EfficientFitResult, out: str | Path, force: bool = False,
                   greybox: dict[str, Any] | None = None) -> Path:
    """:func:`tecctl.surrogate.artifact.save_model` (the one writer of every model kind)."""
    return save_model(result, out, force=force, greybox=greybox)


def load_efficient(path: str | Path) -> EfficientModel:
    """Read an ``arx`` / ``ridge`` / ``arxk`` model directory (validated by
    :func:`~tecctl.surrogate.artifact.load_artifact`)."""
    return EfficientModel.from_artifact(load_artifact(path, kinds=EFFICIENT_VARIANTS))


def fit_summary_row(result: Any, path: Path, plots: list[str]) -> dict[str, Any]:
    """The per-model entry of ``tecctl fit``'s summary for a fit of any kind (``FitResult`` or
    :class:`EfficientFitResult`) written to ``path``: a pure function of its arguments."""
    h = result.history
    return {"path": str(path), "variant": result.variant, "features": result.features,
            "parameters": h["parameters"], "budget": result.budget, "epochs": h["epochs"],
            "best_epoch": h["best_epoch"], "metrics": result.metrics, "plots": plots}


def fit_and_save(ds: Dataset, variant: str, budget: str | int, seed: int, lags: bool,
                 dest: Path, greybox: dict[str, Any] | None, plots: Path | None
                 ) -> dict[str, Any]:
    """``tecctl fit`` for a closed-form variant: fit, write the artifact (and the plots into
    ``plots``); returns :func:`fit_summary_row`."""
    res = fit_efficient(ds, variant, budget, seed=seed, lags=lags)
    save_model(res, dest, force=True, greybox=greybox)
    written: list[str] = []
    if plots is not None:
        from tecctl.surrogate.plots import efficient_plots

        written = [str(p) for p in efficient_plots(res, ds, load_efficient(dest), plots)]
    return fit_summary_row(res, dest, written)
