"""Fitting one surrogate on one budget (section 3.2.4), without leaking the validation set.

Per fit, with seed s:

* the fixed split (:func:`~tecctl.surrogate.features.train_val_split`) gives the training pool and
  the validation rows — the latter are only ever used for the reported metrics;
* the budget (``"3%"`` of the pool or a count) is drawn from the pool with seed s;
* the **monitor** rows — 20 % of the budget, at least 8 — are carved out of the budget with seed s;
  the paper's "validation loss" that drives ReduceLROnPlateau and early stopping is the loss on
  these rows; the network's weights are fitted on the remaining 80 % of the budget ("fit rows");
  at the end the weights of the best monitor epoch are restored;
* the z-score statistics and, for the PINN, the one-node least-squares calibration use the whole
  budget (fit + monitor rows) and nothing else.

Loss: MSE(g, y − base) + λ·mean(g²) with λ = 0.01 for the PINN (Table 1: "Corr. Reg." applies
only to the PINN; PhysFeat and NN have λ = 0, settable). Adam (lr 1e-3, weight decay 1e-5),
ReduceLROnPlateau(factor 0.5, patience 30) on the monitor loss, early stop after 100 epochs
without improvement, batch 256 (reshuffled each epoch, last batch partial), at most 1000 epochs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from tecctl.errors import ConfigError
from tecctl.plant.onenode import OneNodeParams, calibrate_onenode, onenode_dtdt
from tecctl.surrogate.features import (
    DECIMATE,
    Dataset,
    Normaliser,
    budget_rows,
    feature_names,
    monitor_split,
    train_val_split,
)
from tecctl.surrogate.metrics import r2_score, regression_metrics
from tecctl.surrogate.models import Surrogate, count_parameters, state_arrays
from tecctl.surrogate.schema import ACTIVATION, NET, RESIDUAL_NOTE

Progress = Callable[[int, int, float, float], None]  # (epoch, max_epochs, monitor loss, best)


@dataclass
class TrainConfig:
    max_epochs: int = 1000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-5
    plateau_factor: float = 0.5
    plateau_patience: int = 30
    early_stop_patience: int = 100
    lambda_corr: float | None = None  # None: 0.01 for the PINN, 0 otherwise (Table 1)

    def lam(self, variant: str) -> float:
        if self.lambda_corr is not None:
            return float(self.lambda_corr)
        return 0.01 if variant == "pinn" else 0.0


@dataclass
class FitResult:
    variant: str
    features: list[str]
    lags: bool
    normaliser: Normaliser
    physics: OneNodeParams | None  # the PINN's frozen base (None for PhysFeat / NN)
    physics_only: OneNodeParams  # the one-node model calibrated on this budget (for reporting)
    model: Surrogate
    metrics: dict[str, Any]
    budget: dict[str, Any]
    history: dict[str, Any]
    seed: int
    config: TrainConfig
    t_amb: float
    lag_s: float
    data: dict[str, Any] = field(default_factory=dict)
    val_idx: np.ndarray | None = None
    fit_idx: np.ndarray | None = None
    monitor_idx: np.ndarray | None = None
    budget_idx: np.ndarray | None = None

    def weight_arrays(self) -> dict[str, np.ndarray]:
        """The correction net's float32 tensors, keyed as :data:`~tecctl.surrogate.schema.NET`
        names them (what :func:`tecctl.surrogate.artifact.save_model` writes)."""
        return state_arrays(self.model.net)

    def artifact_meta(self) -> dict[str, Any]:
        """This fit's ``meta.json`` body (the artifact adds format, version, checksum, greybox)."""
        h = self.history
        return {
            "module": self.data.get("module"),
            "variant": self.variant,
            "features": list(self.features),
            "lags": bool(self.lags),
            "lag_s": float(self.lag_s),
            "decimate": DECIMATE,
            "u_mode": self.data.get("u_mode", "mean"),
            "t_amb": float(self.t_amb),
            "normalisation": self.normaliser.to_dict(),
            "physics": self.physics.to_dict() if self.physics is not None else None,
            "physics_only": self.physics_only.to_dict(),
            "architecture": {"hidden": NET.hidden, "activation": ACTIVATION,
                             "residual": RESIDUAL_NOTE, "d_in": len(self.features),
                             "parameters": h["parameters"], "layers": list(NET.layers),
                             "output": "base(T,u) + g(x)" if self.physics is not None
                             else "g(x)"},
            "training": {"seed": self.seed, "config": config_dict(self.config),
                         "lambda_corr": h["lambda_corr"], "epochs": h["epochs"],
                         "best_epoch": h["best_epoch"], "best_monitor_loss": h["best_monitor_loss"],
                         "final_lr": h["final_lr"], "stopped_early": h["stopped_early"]},
            "budget": self.budget,
            "data": self.data,
            "metrics": self.metrics,
        }


def train_net(model: Surrogate, x_fit: np.ndarray, c_fit: np.ndarray, x_mon: np.ndarray,
              c_mon: np.ndarray, lam: float, cfg: TrainConfig, generator: torch.Generator,
              progress: Progress | None = None) -> dict[str, Any]:
    """Train ``model.net`` on z-scored inputs and correction targets; returns the history."""
    net = model.net
    xf = torch.as_tensor(x_fit, dtype=torch.float32)
    cf = torch.as_tensor(c_fit, dtype=torch.float32)
    xm = torch.as_tensor(x_mon, dtype=torch.float32)
    cm = torch.as_tensor(c_mon, dtype=torch.float32)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                           fused=True)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, mode="min", factor=cfg.plateau_factor, patience=cfg.plateau_patience)
    n, bs = len(xf), cfg.batch_size
    starts = list(range(0, n, bs))
    best, best_epoch, wait = float("inf"), -1, 0
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    mon_curve: list[float] = []
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        net.train()
        perm = torch.randperm(n, generator=generator)
        xp, cp = xf[perm], cf[perm]
        for s in starts:
            g = net(xp[s:s + bs])
            d = g - cp[s:s + bs]
            loss = (d * d).mean() + lam * (g * g).mean() if lam else (d * d).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            g = net(xm)
            d = g - cm
            mon = float(((d * d).mean() + lam * (g * g).mean()).item())
        mon_curve.append(mon)
        sched.step(mon)
        if mon < best:
            best, best_epoch, wait = mon, epoch, 0
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            wait += 1
        if progress is not None:
            progress(epoch, cfg.max_epochs, mon, best)
        if wait >= cfg.early_stop_patience:
            break
    net.load_state_dict(best_state)
    net.eval()
    return {"epochs": epoch, "best_epoch": best_epoch, "best_monitor_loss": best,
            "monitor_loss": mon_curve, "final_lr": float(opt.param_groups[0]["lr"]),
            "stopped_early": epoch < cfg.max_epochs}


def predict(model: Surrogate, norm: Normaliser, x_raw: np.ndarray, t: np.ndarray, u: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, correction) of a torch model on raw feature rows."""
    with torch.no_grad():
        xz = torch.as_tensor(norm(x_raw), dtype=torch.float32)
        pred, g = model(xz, torch.as_tensor(t, dtype=torch.float32),
                        torch.as_tensor(u, dtype=torch.float32))
    return pred.numpy().astype(float), g.numpy().astype(float)


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush subnormal floats to zero while training, and only then.

    Late in training Adam's moments and the saturating tanh gradients go subnormal, which makes
    x86 CPUs several times slower per epoch. Flushing only rounds values below ~1e-38 (a fit stays
    seeded and reproducible). The switch is process-wide (it sets the CPU's FTZ/DAZ flags), so it
    is turned off again afterwards: other numeric code in the process (numpy, hypothesis) must
    see IEEE subnormals.
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def fit_surrogate(ds: Dataset, variant: str = "pinn", budget: str | int = "100%", seed: int = 0,
                  lags: bool = True, config: TrainConfig | None = None,
                  progress: Progress | None = None, threads: int | None = 1) -> FitResult:
    """Fit one variant on one budget of ``ds``; metrics are on the fixed validation set."""
    cfg = config or TrainConfig()
    if threads:
        torch.set_num_threads(int(threads))
    names = feature_names(variant, lags)
    pool, val = train_val_split(ds.n)
    bud = budget_rows(ds, pool, budget, seed)  # a fraction, a count or a sweep time
    n_budget = len(bud)
    fit_idx, mon_idx = monitor_split(bud, seed)
    t0 = time.perf_counter()

    T, u, y = ds.cols["T"], ds.cols["u"], ds.y
    try:
        phys = calibrate_onenode(T[bud], u[bud], y[bud], ds.t_amb)
    except ValueError as exc:  # pragma: no cover - guarded by MIN_BUDGET
        raise ConfigError(f"budget too small for the one-node calibration: {exc}") from None
    physics = phys if variant == "pinn" else None

    x_all = ds.features(names)
    norm = Normaliser.fit(names, x_all[bud])
    xz = norm(x_all)
    base = onenode_dtdt(physics, T, u) if physics is not None else np.zeros_like(y)
    corr_target = y - base

    gen = torch.Generator().manual_seed(int(seed))
    model = Surrogate(len(names), physics, generator=gen)
    lam = cfg.lam(variant)
    with flush_denormals():
        hist = train_net(model, xz[fit_idx], corr_target[fit_idx], xz[mon_idx],
                         corr_target[mon_idx], lam, cfg, gen, progress)
    fit_s = time.perf_counter() - t0

    pred, g = predict(model, norm, x_all[val], T[val], u[val])
    m = regression_metrics(y[val], pred, g)
    phys_val = onenode_dtdt(phys, T[val], u[val])
    m["physics_r2"] = r2_score(y[val], phys_val)
    if ds.y_true is not None:
        m["r2_true"] = r2_score(ds.y_true[val], pred)
        m["mse_true"] = float(np.mean((pred - ds.y_true[val]) ** 2))
        m["physics_r2_true"] = r2_score(ds.y_true[val], phys_val)
    m["n_validation"] = len(val)
    m["fit_time_s"] = fit_s
    budget_info = {"spec": str(budget), "n": int(n_budget), "pool": len(pool),
                   "fraction": n_budget / len(pool), "n_fit": len(fit_idx),
                   "n_monitor": len(mon_idx), "n_validation": len(val)}
    data = {**ds.source, "rows": ds.n, "training_rows_sha256": ds.rows_hash(bud)}
    hist["parameters"] = count_parameters(model.net)
    hist["lambda_corr"] = lam
    return FitResult(variant=variant, features=names, lags=lags, normaliser=norm,
                     physics=physics, physics_only=phys, model=model, metrics=m,
                     budget=budget_info, history=hist, seed=int(seed), config=cfg,
                     t_amb=ds.t_amb, lag_s=ds.step_s * ds.lag_steps, data=data, val_idx=val,
                     fit_idx=fit_idx, monitor_idx=mon_idx, budget_idx=bud)


def config_dict(cfg: TrainConfig) -> dict[str, Any]:
    return asdict(cfg)
