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
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from tecctl import __version__
from tecctl.errors import ConfigError
from tecctl.plant.onenode import calibrate_onenode, onenode_dtdt
from tecctl.surrogate.artifact import (
    FORMAT,
    META,
    WEIGHTS,
    _json_default,
    prepare_out,
    read_meta,
    read_weights,
)
from tecctl.surrogate.features import (
    COLUMNS,
    DECIMATE,
    Dataset,
    parse_budget,
    select_budget,
    train_val_split,
)
from tecctl.surrogate.metrics import r2_score, regression_metrics

EFFICIENT_VARIANTS = ("arxk", "arx", "ridge")
DEFAULT_VARIANT = "arxk"

BASE_FEATURES = {
    "arx": ["1", "dT", "dT_lag1", "dT_lag2", "u", "u_lag1", "u_lag2", "u2"],
    "ridge": ["1", "dT", "dT_lag1", "dT_lag2", "u", "u_lag1", "u_lag2", "u2", "u2_lag1",
              "u2_lag2", "u_dT", "u_dT_lag1", "u_dT_lag2", "dT_sq"],
}
BASE_FEATURES["arxk"] = BASE_FEATURES["arx"]
KERNEL_INPUTS = ["T", "T_lag1", "T_lag2", "u", "u_lag1", "u_lag2"]
LENGTH_SCALES = (0.5, 1.0, 2.0, 4.0)  # in z-score units of the kernel inputs
KERNEL_LAMBDAS = tuple(float(v) for v in np.logspace(-4, 1, 16))
BASE_LAMBDAS = tuple(float(v) for v in np.logspace(-10, 0, 21))  # relative to n (z-scored)
MAX_CENTERS = 600
JITTER = 1e-8


def base_matrix(names: Sequence[str], cols: Mapping[str, Any], t_amb: float) -> np.ndarray:
    """The regressor matrix (..., len(names)) from row columns (arrays or scalars, broadcast)."""
    a = {k: np.asarray(cols[k], dtype=float) for k in COLUMNS if k in cols}
    d0, d1, d2 = a["T"] - t_amb, a["T_lag1"] - t_amb, a["T_lag2"] - t_amb
    u0, u1, u2 = a["u"], a["u_lag1"], a["u_lag2"]
    table = {"dT": d0, "dT_lag1": d1, "dT_lag2": d2, "u": u0, "u_lag1": u1, "u_lag2": u2,
             "u2": u0 * u0, "u2_lag1": u1 * u1, "u2_lag2": u2 * u2, "u_dT": u0 * d0,
             "u_dT_lag1": u1 * d1, "u_dT_lag2": u2 * d2, "dT_sq": d0 * d0}
    out = []
    for n in names:
        if n == "1":
            out.append(np.ones_like(d0 + u0))
        elif n in table:
            out.append(table[n])
        else:
            raise ConfigError(f"unknown regressor {n!r}")
    return np.stack(np.broadcast_arrays(*out), axis=-1)


def kernel_matrix(cols: Mapping[str, Any]) -> np.ndarray:
    return np.stack(np.broadcast_arrays(*[np.asarray(cols[k], dtype=float)
                                          for k in KERNEL_INPUTS]), axis=-1)


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum(np.sum(a * a, -1)[..., None] + np.sum(b * b, -1)[None, :] - 2.0 * a @ b.T,
                      0.0)


# ---- the model ---------------------------------------------------------------------------------

@dataclass
class EfficientModel:
    """A fitted ``arx`` / ``ridge`` / ``arxk`` model; :meth:`predict` is the one inference path
    (the same code serves training-time predictions and the loaded artifact)."""

    variant: str
    base_names: list[str]
    t_amb: float
    base_mean: np.ndarray
    base_std: np.ndarray
    coef: np.ndarray
    kernel: dict[str, Any] | None = None  # mean, std, centers, alpha, length_scale, lam
    lag_s: float = 0.5
    meta: dict[str, Any] = field(default_factory=dict)

    def base(self, cols: Mapping[str, Any]) -> np.ndarray:
        x = base_matrix(self.base_names, cols, self.t_amb)
        return ((x - self.base_mean) / self.base_std) @ self.coef

    def correction(self, cols: Mapping[str, Any]) -> np.ndarray:
        k = self.kernel
        if k is None:
            return np.zeros(np.shape(self.base(cols)))
        z = (kernel_matrix(cols) - k["mean"]) / k["std"]
        shape = z.shape[:-1]
        z2 = z.reshape(-1, z.shape[-1])
        g = np.exp(-0.5 * _sqdist(z2, k["centers"]) / k["length_scale"] ** 2) @ k["alpha"]
        return g.reshape(shape)

    def predict(self, cols: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(dT/dt, correction) in K/s for row columns t, T, u, T_lag1, u_lag1, T_lag2, u_lag2."""
        g = self.correction(cols)
        return self.base(cols) + g, g

    # the controller's predictor interface (tecctl.control.hybrid.SurrogateRateModel)
    @property
    def u_mode(self) -> str:
        return str(self.meta.get("u_mode", "mean"))

    def dtdt(self, t: Any = 0.0, T: Any = None, u: Any = None, T_lag1: Any = None,
             u_lag1: Any = None, T_lag2: Any = None, u_lag2: Any = None) -> np.ndarray:
        cols = {"t": t, "T": T, "u": u, "T_lag1": T_lag1, "u_lag1": u_lag1, "T_lag2": T_lag2,
                "u_lag2": u_lag2}
        missing = [k for k, v in cols.items() if v is None]
        if missing:
            raise ConfigError(f"{self.variant} model needs the lagged inputs ({', '.join(missing)})")
        return self.predict(cols)[0]

    def dtdt_grid(self, u: np.ndarray, t: float, T: float, T_lag1: Any = None,
                  u_lag1: Any = None, T_lag2: Any = None, u_lag2: Any = None) -> np.ndarray:
        return self.dtdt(t, T, np.asarray(u, dtype=float), T_lag1, u_lag1, T_lag2, u_lag2)

    def predict_raw(self, rows: np.ndarray) -> np.ndarray:
        r = np.asarray(rows, dtype=float)
        return self.predict({k: r[..., j] for j, k in enumerate(COLUMNS)})[0]

    @property
    def parameters(self) -> int:
        n = int(self.coef.size)
        if self.kernel is not None:
            n += int(self.kernel["alpha"].size)
        return n

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"base.coef": np.ascontiguousarray(self.coef, dtype=np.float64)}
        if self.kernel is not None:
            out["kernel.centers"] = np.ascontiguousarray(self.kernel["centers"], dtype=np.float64)
            out["kernel.alpha"] = np.ascontiguousarray(self.kernel["alpha"], dtype=np.float64)
        return out


# ---- fitting -----------------------------------------------------------------------------------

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


def fit_efficient(ds: Dataset, variant: str = DEFAULT_VARIANT, budget: str | int = "100%",
                  seed: int = 0, lags: bool = True) -> EfficientFitResult:
    """Fit one efficient variant on one budget of ``ds`` (the same split, budget draw and
    validation rows as :func:`tecctl.surrogate.train.fit_surrogate`)."""
    if not lags:
        raise ConfigError(f"the {variant} model is built on the lagged inputs; --no-lags applies "
                          "to the paper's variants only")
    pool, val = train_val_split(ds.n)
    n_budget = parse_budget(budget, len(pool))
    bud = select_budget(pool, n_budget, seed)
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


# ---- artifact ----------------------------------------------------------------------------------

def save_efficient(result: EfficientFitResult, out: str | Path, force: bool = False,
                   greybox: dict[str, Any] | None = None) -> Path:
    from safetensors.numpy import save_file

    p = Path(out)
    prepare_out(p, force)
    mdl = result.model
    save_file(mdl.arrays(), str(p / WEIGHTS), metadata={"format": FORMAT, "variant": mdl.variant})
    sha = hashlib.sha256((p / WEIGHTS).read_bytes()).hexdigest()
    kern = None
    if mdl.kernel is not None:
        kern = {"inputs": KERNEL_INPUTS, "mean": mdl.kernel["mean"].tolist(),
                "std": mdl.kernel["std"].tolist(), "type": "rbf",
                **{k: mdl.kernel[k] for k in ("length_scale", "lam", "loo_mse", "n_centers")}}
    meta = {
        "format": FORMAT,
        "tecctl_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "module": result.data.get("module"),
        "variant": mdl.variant,
        "features": list(COLUMNS),
        "lags": True,
        "lag_s": float(result.lag_s),
        "decimate": DECIMATE,
        "u_mode": mdl.u_mode,
        "target_stencil": "central",
        "t_amb": float(result.t_amb),
        "base": {"regressors": mdl.base_names, "mean": mdl.base_mean.tolist(),
                 "std": mdl.base_std.tolist(), **mdl.meta.get("base_fit", {})},
        "kernel": kern,
        "physics": None,
        "physics_only": result.physics_only.to_dict(),
        "architecture": {"type": "ARX ridge" + (" + RBF kernel-ridge correction"
                                                if kern else ""),
                         "parameters": mdl.parameters,
                         "output": "w·φ(x) + k(x)·α" if kern else "w·φ(x)"},
        "training": {"seed": result.seed, "method": "closed form (GCV / LOO hyper-parameters)",
                     "epochs": 0},
        "budget": result.budget,
        "data": result.data,
        "metrics": result.metrics,
        "weights": WEIGHTS,
        "weights_sha256": sha,
        "greybox": greybox,
    }
    tmp = p / (META + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    os.replace(tmp, p / META)
    return p


def load_efficient(path: str | Path) -> EfficientModel:
    """Read an ``arx`` / ``ridge`` / ``arxk`` model directory (safetensors numpy reader + JSON)."""
    p, meta = read_meta(path)
    variant = meta.get("variant")
    if variant not in EFFICIENT_VARIANTS:
        raise ConfigError(f"{p}: not an efficient model (variant {variant!r})")
    base = meta.get("base") or {}
    if base.get("regressors") != BASE_FEATURES[variant]:
        raise ConfigError(f"{p}: regressors {base.get('regressors')} are not what this tecctl "
                          f"computes for a {variant} model; refit it")
    arrays = read_weights(p, meta)
    want = {"base.coef"} | ({"kernel.centers", "kernel.alpha"} if variant == "arxk" else set())
    if set(arrays) != want or arrays["base.coef"].shape != (len(BASE_FEATURES[variant]),):
        raise ConfigError(f"{p / WEIGHTS}: unexpected tensors {sorted(arrays)}")
    kernel = None
    if variant == "arxk":
        k = meta.get("kernel") or {}
        if k.get("inputs") != KERNEL_INPUTS:
            raise ConfigError(f"{p / META}: kernel inputs do not match this tecctl")
        kernel = {"mean": np.asarray(k["mean"], dtype=float),
                  "std": np.asarray(k["std"], dtype=float),
                  "centers": arrays["kernel.centers"].astype(float),
                  "alpha": arrays["kernel.alpha"].astype(float),
                  "length_scale": float(k["length_scale"]), "lam": float(k["lam"])}
    return EfficientModel(variant=variant, base_names=list(base["regressors"]),
                          t_amb=float(meta["t_amb"]),
                          base_mean=np.asarray(base["mean"], dtype=float),
                          base_std=np.asarray(base["std"], dtype=float),
                          coef=arrays["base.coef"].astype(float), kernel=kernel,
                          lag_s=float(meta["lag_s"]), meta=meta)


def is_efficient_dir(path: str | Path) -> bool:
    p = Path(path)
    try:
        return json.loads((p / META).read_text()).get("variant") in EFFICIENT_VARIANTS
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return False


def efficient_plots(result: EfficientFitResult, ds: Dataset, model: EfficientModel,
                    out: str | Path) -> list[Path]:
    """The scatter (Fig. 2) and the base / output / correction map (Fig. 4) for an efficient
    model (the map's first panel is the model's ARX base, not the one-node physics)."""
    from tecctl.surrogate.plots import correction_plot, scatter_plot

    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    val = result.val_idx
    pred = model.predict({k: v[val] for k, v in ds.cols.items()})[0]
    title = (f"{result.variant} · budget {result.budget['n']} · validation R² "
             f"{result.metrics['r2']:.4f}")
    return [scatter_plot(ds.y[val], pred, title, d / f"scatter_{result.variant}.png"),
            correction_plot(model, d / f"correction_{result.variant}.png")]


def fit_and_save(ds: Dataset, variant: str, budget: str | int, seed: int, lags: bool,
                 dest: Path, greybox: dict[str, Any] | None, plots: Path | None
                 ) -> dict[str, Any]:
    """``tecctl fit`` for an efficient variant: fit, write the artifact (and plots); the
    command's per-model summary entry."""
    res = fit_efficient(ds, variant, budget, seed=seed, lags=lags)
    save_efficient(res, dest, force=True, greybox=greybox)
    written: list[str] = []
    if plots is not None:
        written = [str(p) for p in efficient_plots(res, ds, load_efficient(dest), plots)]
    return {"path": str(dest), "variant": variant, "features": res.features,
            "parameters": res.history["parameters"], "budget": res.budget, "epochs": 0,
            "best_epoch": 0, "metrics": res.metrics, "plots": written}
