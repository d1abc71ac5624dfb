"""Validation metrics of Table 2: MSE, RMSE (K/s), MAE (K/s), R², mean |correction|."""

from __future__ import annotations

from typing import Any

import numpy as np


def r2_score(y: np.ndarray, pred: np.ndarray) -> float:
    y = np.asarray(y, dtype=float)
    ss_res = float(np.sum((y - np.asarray(pred, dtype=float)) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")


def regression_metrics(y: np.ndarray, pred: np.ndarray, correction: np.ndarray | None = None
                       ) -> dict[str, Any]:
    err = np.asarray(pred, dtype=float) - np.asarray(y, dtype=float)
    mse = float(np.mean(err * err))
    out: dict[str, Any] = {"mse": mse, "rmse_ks": float(np.sqrt(mse)),
                           "mae_ks": float(np.mean(np.abs(err))), "r2": r2_score(y, pred)}
    if correction is not None:
        out["mean_abs_correction_ks"] = float(np.mean(np.abs(correction)))
    return out
