"""Checks of a model directory's content against :mod:`.schema`, each failure one line.

A model that loads must be usable: every tensor and every statistic finite, every std strictly
positive, every tensor the shape the schema gives for its variant. numpy only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.surrogate.schema import (
    BASE_FEATURES,
    KERNEL_INPUTS,
    META,
    NET,
    WEIGHTS,
    efficient_shapes,
)


def check_finite(where: Path, arrays: dict[str, np.ndarray]) -> None:
    """Refuse a tensor with a NaN or an infinity."""
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{where}: tensor {name} has non-finite values; refit it")


def check_common(where: Path, meta: dict[str, Any]) -> None:
    """The scalars every kind uses at inference: the one-node physics, T_amb, the lag Δ."""
    for key, value in (meta.get("physics") or {}).items():
        scalar(where, f"physics.{key}", value)
    scalar(where, "t_amb", meta.get("t_amb"))
    scalar(where, "lag_s", meta.get("lag_s"), positive=True)


def vector(where: Path, name: str, value: Any, n: int, positive: bool = False) -> None:
    """Refuse a meta.json statistic that is not ``n`` finite numbers (all > 0 if ``positive``)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {name} is not a list of numbers") from None
    if a.shape != (n,):
        raise ConfigError(f"{where}: {name} has shape {a.shape}, expected ({n},)")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: {name} has non-finite values; refit it")
    if positive and np.any(a <= 0.0):
        raise ConfigError(f"{where}: {name} has zero or negative entries (a degenerate "
                          "normalisation); refit it")


def scalar(where: Path, name: str, value: Any, positive: bool = False) -> None:
    """Refuse a meta.json number that is missing, not finite (or not > 0 if ``positive``)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and value <= 0):
        raise ConfigError(f"{where}: {name} = {value!r} is not a finite"
                          f"{' positive' if positive else ''} number")


def shapes(where: Path, arrays: dict[str, np.ndarray], want: dict[str, tuple[int, ...]]) -> None:
    """Refuse tensors whose names or shapes differ from the schema's ``want``."""
    if set(arrays) != set(want):
        raise ConfigError(f"{where}: unexpected tensors {sorted(arrays)} (expected {sorted(want)})")
    for name, shape in want.items():
        if arrays[name].shape != shape:
            raise ConfigError(f"{where}: tensor {name} has shape {arrays[name].shape}, the "
                              f"schema needs {shape}")


def check_paper(p: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """A pinn / physfeat / nn directory ``p``: the net's tensors against :data:`NET` for its
    feature count, and its z-score statistics."""
    feats = meta["features"]
    shapes(p / WEIGHTS, arrays, NET.shapes(len(feats)))
    norm = meta.get("normalisation") or {}
    if norm.get("names") != feats:
        raise ConfigError(f"{p / META}: normalisation statistics do not match the features")
    vector(p / META, "normalisation.mean", norm.get("mean"), len(feats))
    vector(p / META, "normalisation.std", norm.get("std"), len(feats), positive=True)


def check_efficient(p: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """An arxk / arx / ridge directory ``p`` (regressor names already checked): its tensors
    against :func:`efficient_shapes`, its statistics and kernel hyper-parameters."""
    variant, base = meta["variant"], meta.get("base") or {}
    n_reg = len(BASE_FEATURES[variant])
    vector(p / META, "base.mean", base.get("mean"), n_reg)
    vector(p / META, "base.std", base.get("std"), n_reg, positive=True)
    alpha = arrays.get("kernel.alpha")
    n_centers = alpha.shape[0] if alpha is not None and alpha.ndim else 0  # then: shape error
    shapes(p / WEIGHTS, arrays, efficient_shapes(variant, n_centers))
    if variant == "arxk":
        k = meta.get("kernel") or {}
        if k.get("inputs") != KERNEL_INPUTS:
            raise ConfigError(f"{p / META}: kernel inputs do not match this tecctl")
        vector(p / META, "kernel.mean", k.get("mean"), len(KERNEL_INPUTS))
        vector(p / META, "kernel.std", k.get("std"), len(KERNEL_INPUTS), positive=True)
        scalar(p / META, "kernel.length_scale", k.get("length_scale"), positive=True)
        scalar(p / META, "kernel.lam", k.get("lam"))
