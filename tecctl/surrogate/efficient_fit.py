"""Fitting the closed-form surrogates on one budget (numpy only; see :mod:`.efficient` for the
method). No monitor rows are carved out (nothing is early-stopped); hyper-parameters come from
GCV/LOO on the budget rows, and nothing sees the validation set.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.plant.onenode import calibrate_onenode, onenode_dtdt
from tecctl.surrogate.efficient_model import EfficientModel, _sqdist, base_matrix, kernel_matrix
from tecctl.surrogate.features import (
    COLUMNS,
    DECIMATE,
    Dataset,
    budget_rows,
    train_val_split,
)
from tecctl.surrogate.metrics import r2_score, regression_metrics
from tecctl.surrogate.schema import BASE_FEATURES, EFFICIENT_VARIANTS, KERNEL_INPUTS

DEFAULT_VARIANT = "arxk"
LENGTH_SCALES = (0.5, 1.0, 2.0, 4.0)  # in z-score units of the kernel inputs
KERNEL_LAMBDAS = tuple(float(v) for v in np.logspace(-4, 1, 16))
BASE_LAMBDAS = tuple(float(v) for v in np.logspace(-10, 0, 21))  # relative to n (z-scored)
MAX_CENTERS = 600
JITTER = 1e-8


def _ridge_gcv(a: np.ndarray, y: np.ndarray, lams: Sequence[float]
               ) -> tuple[np.ndarray, float, float]:
    """Ridge on columns ``a`` (the first is the unpenalised intercept, handled by centring);
    λ (relative to n) by generalised cross-validation. Returns (coef, λ, GCV score)."""
    n = len(y)
    ym = float(y.mean())
    ac = a[:, 1:] - a[:, 1:].mean(axis=0)
    u_, s, vt = np.linalg.svd(ac, full_matrices=False)
    uy = u_.T @ (y - ym)
    best: tuple[float, float, np.ndarray] | None = None
    for lam in lams:
        lam_n = lam * n
        f = s * s / (s * s + lam_n)
        r = (y - ym) - u_ @ (f * uy)
        df = 1.0 + float(f.sum())
        g = float(np.mean(r * r)) / max(1.0 - df / n, 1e-6) ** 2
        if best is None or g < best[0]:
            best = (g, lam, vt.T @ (s / (s * s + lam_n) * uy))
    assert best is not None
    w = best[2]
    intercept = ym - float(a[:, 1:].mean(axis=0) @ w)
    return np.concatenate([[intercept], w]), best[1], best[0]


def _kernel_fit(z: np.ndarray, r: np.ndarray, seed: int) -> dict[str, Any]:
    """Kernel ridge on residuals ``r`` at z-scored inputs ``z``: (length scale, λ) by the closed
    form leave-one-out error of the linear smoother; subset of regressors above MAX_CENTERS."""
    n = len(r)
    if n > MAX_CENTERS:
        rng = np.random.default_rng([seed, 7])
        cidx = np.sort(rng.choice(n, size=MAX_CENTERS, replace=False))
    else:
        cidx = np.arange(n)
    c = z[cidx]
    best: tuple[float, float, float] | None = None
    for ls in LENGTH_SCALES:
        knm = np.exp(-0.5 * _sqdist(z, c) / ls**2)
        kmm = knm[cidx] + JITTER * np.eye(len(cidx))
        # H(λ) = Knm (Kmn Knm + λ Kmm)^-1 Kmn = B diag(1/(e+λ)) Bᵀ with Kmm = L Lᵀ
        chol = np.linalg.cholesky(kmm)
        bl = np.linalg.solve(chol, knm.T).T  # Knm L^-T
        e, q = np.linalg.eigh(bl.T @ bl)
        b = bl @ q
        br = b.T @ r
        b2 = b * b
        for lam in KERNEL_LAMBDAS:
            inv = 1.0 / (np.maximum(e, 0.0) + lam)
            fit = b @ (inv * br)
            hdiag = b2 @ inv
            loo = float(np.mean(((r - fit) / np.maximum(1.0 - hdiag, 1e-6)) ** 2))
            if best is None or loo < best[0]:
                best = (loo, ls, lam)
    assert best is not None
    _, ls, lam = best
    knm = np.exp(-0.5 * _sqdist(z, c) / ls**2)
    kmm = knm[cidx] + JITTER * np.eye(len(cidx))
    alpha = np.linalg.solve(knm.T @ knm + lam * kmm, knm.T @ r)
    return {"centers": c, "alpha": alpha, "length_scale": float(ls), "lam": float(lam),
            "loo_mse": float(best[0]), "n_centers": len(cidx)}


def fit_model(cols: Mapping[str, np.ndarray], y: np.ndarray, variant: str, t_amb: float,
              seed: int = 0, lag_s: float = 0.5) -> EfficientModel:
    """Fit one efficient model on the rows given (a budget: nothing else)."""
    if variant not in EFFICIENT_VARIANTS:
        raise ConfigError(f"unknown efficient model {variant!r}; choose one of "
                          f"{', '.join(EFFICIENT_VARIANTS)}")
    names = BASE_FEATURES[variant]
    x = base_matrix(names, cols, t_amb)
    mean, std = x.mean(axis=0), x.std(axis=0)
    mean[0], std[0] = 0.0, 1.0
    std = np.where(std > 1e-12, std, 1.0)
    coef, lam, gcv = _ridge_gcv((x - mean) / std, y, BASE_LAMBDAS)
    model = EfficientModel(variant, list(names), float(t_amb), mean, std, coef, lag_s=lag_s)
    model.meta["base_fit"] = {"lambda_rel": lam, "gcv_mse": gcv}
    if variant == "arxk":
        kx = kernel_matrix(cols)
        km, ks = kx.mean(axis=0), kx.std(axis=0)
        ks = np.where(ks > 1e-12, ks, 1.0)
        resid = y - model.base(cols)
        k = _kernel_fit((kx - km) / ks, resid, seed)
        model.kernel = {"mean": km, "std": ks, **k}
    return model


@dataclass
class EfficientFitResult:
    """What ``tecctl fit`` and the benchmark need from one fit (mirrors FitResult's fields)."""

    variant: str
    features: list[str]
    model: EfficientModel
    metrics: dict[str, Any]
    budget: dict[str, Any]
    history: dict[str, Any]
    seed: int
    t_amb: float
    lag_s: float
    data: dict[str, Any]
    physics_only: Any
    val_idx: np.ndarray
    budget_idx: np.ndarray
    train_pred: np.ndarray  # the model's predictions on the validation rows at fit time

    def weight_arrays(self) -> dict[str, np.ndarray]:
        """The float64 tensors :func:`~tecctl.surrogate.artifact.save_model` writes."""
        return self.model.arrays()

    def artifact_meta(self) -> dict[str, Any]:
        """This fit's ``meta.json`` body (the artifact adds format, version, checksum, greybox)."""
        mdl = self.model
        kern = None
        if mdl.kernel is not None:
            kern = {"inputs": KERNEL_INPUTS, "mean": mdl.kernel["mean"].tolist(),
                    "std": mdl.kernel["std"].tolist(), "type": "rbf",
                    **{k: mdl.kernel[k] for k in ("length_scale", "lam", "loo_mse", "n_centers")}}
        return {
            "module": self.data.get("module"),
            "variant": mdl.variant,
            "features": list(COLUMNS),
            "lags": True,
            "lag_s": float(self.lag_s),
            "decimate": DECIMATE,
            "u_mode": mdl.u_mode,
            "target_stencil": "central",
            "t_amb": float(self.t_amb),
            "base": {"regressors": mdl.base_names, "mean": mdl.base_mean.tolist(),
                     "std": mdl.base_std.tolist(), **mdl.meta.get("base_fit", {})},
            "kernel": kern,
            "physics": None,
            "physics_only": self.physics_only.to_dict(),
            "architecture": {"type": "ARX ridge" + (" + RBF kernel-ridge correction"
                                                    if kern else ""),
                             "parameters": mdl.parameters,
                             "output": "w·φ(x) + k(x)·α" if kern else "w·φ(x)"},
            "training": {"seed": self.seed, "method": "closed form (GCV / LOO hyper-parameters)",
                         "epochs": 0},
            "budget": self.budget,
            "data": self.data,
            "metrics": self.metrics,
        }


def fit_efficient(ds: Dataset, variant: str = DEFAULT_VARIANT, budget: str | int = "100%",
                  seed: int = 0, lags: bool = True) -> EfficientFitResult:
    """Fit one efficient variant on one budget of ``ds`` (the same split, budget draw and
    validation rows as :func:`tecctl.surrogate.train.fit_surrogate`)."""
    if not lags:
        raise ConfigError(f"the {variant} model is built on the lagged inputs; --no-lags applies "
                          "to the paper's variants only")
    pool, val = train_val_split(ds.n)
    bud = budget_rows(ds, pool, budget, seed)  # a fraction, a count or a sweep time
    n_budget = len(bud)
    t0 = time.perf_counter()
    cols_b = {k: v[bud] for k, v in ds.cols.items()}
    lag_s = ds.step_s * ds.lag_steps
    model = fit_model(cols_b, ds.y[bud], variant, ds.t_amb, seed=seed, lag_s=lag_s)
    fit_s = time.perf_counter() - t0
    model.meta["u_mode"] = ds.source.get("u_mode", "mean")
    cols_v = {k: v[val] for k, v in ds.cols.items()}
    pred, g = model.predict(cols_v)
    m = regression_metrics(ds.y[val], pred, g)
    T, u = ds.cols["T"], ds.cols["u"]
    phys = calibrate_onenode(T[bud], u[bud], ds.y[bud], ds.t_amb)
    phys_val = onenode_dtdt(phys, T[val], u[val])
    m["physics_r2"] = r2_score(ds.y[val], phys_val)
    if ds.y_true is not None:
        m["r2_true"] = r2_score(ds.y_true[val], pred)
        m["mse_true"] = float(np.mean((pred - ds.y_true[val]) ** 2))
        m["physics_r2_true"] = r2_score(ds.y_true[val], phys_val)
    m["n_validation"] = len(val)
    m["fit_time_s"] = fit_s
    budget_info = {"spec": str(budget), "n": int(n_budget), "pool": len(pool),
                   "fraction": n_budget / len(pool), "n_fit": int(n_budget), "n_monitor": 0,
                   "n_validation": len(val)}
    data = {**ds.source, "rows": ds.n, "training_rows_sha256": ds.rows_hash(bud)}
    hist: dict[str, Any] = {"parameters": model.parameters, "epochs": 0, "best_epoch": 0,
                            "base_fit": model.meta["base_fit"]}
    if model.kernel is not None:
        hist["kernel"] = {k: model.kernel[k] for k in ("length_scale", "lam", "loo_mse",
                                                        "n_centers")}
    return EfficientFitResult(variant=variant, features=list(COLUMNS), model=model, metrics=m,
                              budget=budget_info, history=hist, seed=int(seed), t_amb=ds.t_amb,
                              lag_s=lag_s, data=data, physics_only=phys, val_idx=val,
                              budget_idx=bud, train_pred=pred)
