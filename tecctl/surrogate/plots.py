"""Figures 2 and 4 of the paper for one fitted model (matplotlib, Agg backend, imported lazily)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def scatter_plot(y: np.ndarray, pred: np.ndarray, title: str, path: Path) -> Path:
    """Predicted vs true dT/dt on the validation set (Figure 2)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=120)
    ax.scatter(y, pred, s=3, alpha=0.4, lw=0)
    lo, hi = float(min(y.min(), pred.min())), float(max(y.max(), pred.max()))
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    ax.set_xlabel("true dT/dt (K/s)")
    ax.set_ylabel("predicted dT/dt (K/s)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def correction_plot(surrogate: Any, path: Path, t_range: tuple[float, float] = (15.0, 40.0),
                    u_range: tuple[float, float] = (-1.5, 1.5), n: int = 81) -> Path:
    """Physics, full output and correction over (T, u) at a steady history (T and u held, so
    the lags equal the present values; Figure 4). ``surrogate`` is any Predictor."""
    plt = _plt()
    tg, ug = np.meshgrid(np.linspace(*t_range, n), np.linspace(*u_range, n))
    cols = {"t": np.full_like(tg, 30.0), "T": tg, "u": ug, "T_lag1": tg, "u_lag1": ug,
            "T_lag2": tg, "u_lag2": ug}
    pred, corr = surrogate.predict(cols)
    base = pred - corr
    panels = [("one-node physics", base), ("full output", pred), ("correction", corr)]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=120)
    for ax, (name, z) in zip(axes, panels, strict=True):
        im = ax.pcolormesh(tg, ug, z, shading="auto", cmap="RdBu_r",
                           vmin=-np.max(np.abs(z)) or -1, vmax=np.max(np.abs(z)) or 1)
        fig.colorbar(im, ax=ax, label="K/s")
        ax.set_xlabel("T (°C)")
        ax.set_ylabel("u (A)")
        ax.set_title(f"{surrogate.variant}: {name}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def fit_plots(result: Any, ds: Any, surrogate: Any, out: str | Path) -> list[Path]:
    """Both figures for a fit into directory ``out``; returns the written paths."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    val = result.val_idx
    x = ds.features(result.features, val)
    pred = surrogate.correction(x) + surrogate.base(ds.cols["T"][val], ds.cols["u"][val])
    m = result.metrics
    title = (f"{result.variant} · budget {result.budget['n']} · validation R² {m['r2']:.4f}")
    return [scatter_plot(ds.y[val], pred, title, d / f"scatter_{result.variant}.png"),
            correction_plot(surrogate, d / f"correction_{result.variant}.png")]


def efficient_plots(result: Any, ds: Any, model: Any, out: str | Path) -> list[Path]:
    """The scatter (Fig. 2) and the base / output / correction map (Fig. 4) for a closed-form
    model (an ``EfficientModel``; the map's first panel is its ARX base, not the one-node
    physics); returns the written paths."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    val = result.val_idx
    pred = model.predict({k: v[val] for k, v in ds.cols.items()})[0]
    title = (f"{result.variant} · budget {result.budget['n']} · validation R² "
             f"{result.metrics['r2']:.4f}")
    return [scatter_plot(ds.y[val], pred, title, d / f"scatter_{result.variant}.png"),
            correction_plot(model, d / f"correction_{result.variant}.png")]


def efficiency_plot(rows: list[dict[str, Any]], path: str | Path,
                    paper: list[dict[str, Any]] | None = None) -> Path:
    """Figure 3: validation MSE (log-log) and R² vs training-set size for PINN and NN.
    ``rows``: dicts with n, pinn_mse, nn_mse, pinn_r2, nn_r2 (and optional *_std)."""
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=120)
    n = np.array([r["n"] for r in rows], dtype=float)
    for key, colour in (("pinn", "C0"), ("nn", "C3")):
        a.loglog(n, [r[f"{key}_mse"] for r in rows], "o-", color=colour, label=f"{key} (ours)")
        b.errorbar(n, [r[f"{key}_r2"] for r in rows], yerr=[r.get(f"{key}_r2_std", 0) for r in rows],
                   fmt="o-", color=colour, capsize=3, label=f"{key} (ours)")
        if paper:
            pn = [p["n"] for p in paper]
            a.loglog(pn, [p[f"{key}_mse"] for p in paper], "x:", color=colour, alpha=0.6,
                     label=f"{key} (paper)")
            b.plot(pn, [p[f"{key}_r2"] for p in paper], "x:", color=colour, alpha=0.6,
                   label=f"{key} (paper)")
    a.set_xlabel("training samples")
    a.set_ylabel("validation MSE (K²/s²)")
    b.set_xscale("log")
    b.set_xlabel("training samples")
    b.set_ylabel("validation R²")
    for ax in (a, b):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
