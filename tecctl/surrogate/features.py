"""From a sweep log to the paper's surrogate dataset (sections 3.2.2 and 4.1). numpy only.

Pipeline, run by run (nothing ever crosses a run boundary):

1. **Decimate** by ``decimate`` (5: 0.1 s → 0.5 s) by keeping every 5th sample of the run,
   starting at its first sample.
2. **Lags**: with Δ = ``lag_s`` (0.5 s, one decimated step) each row k carries
   ``[t, T(t), u(t), T(t−Δ), u(t−Δ), T(t−2Δ), u(t−2Δ)]`` taken from rows k, k−1, k−2 of the
   *same* run. ``T`` is the logged (noisy) ``tc_c`` at the decimated instant; ``t`` is the time
   since the run began; ``u`` comes from ``i_set_a``, the current held over the next 0.1 s sample
   period (positive heats the cold side). By default (``u_mode="mean"``) the decimated u(t) is the
   mean of ``i_set_a`` over the 0.5 s period that starts at t, i.e. the (average) current held
   over the next *decimated* period — the anti-aliased decimation of a zero-order-hold input, and
   what a controller holding a current for the next 0.5 s supplies. ``u_mode="point"`` keeps the
   command at the instant (plain decimation, the paper's literal recipe): with the calibration
   profile's sine and chirp runs the current then changes unseen between rows, which caps every
   model near R² ≈ 0.97 (see benchmarks/reports/surrogate.md).
3. **Target** dT/dt by the central-difference stencil of ``np.gradient`` on the decimated noisy
   Tc of the run, ``y(k) = (T(k+1) − T(k−1)) / (2h)``, h = 0.5 s. Only rows with a full central
   stencil *and* both lags are kept (k = 2 … n−2 of each run), so every target uses the same
   stencil (np.gradient's one-sided edge rows are dropped). When the log carries simulator truth,
   the same stencil on ``sim_tc_c`` gives the noise-free target ``y_true``.
   Note: half of that stencil, (T(k) − T(k−1))/2h, is the lag feature ``dT1`` / 2h, so the lag
   features carry part of the target by construction — with the noisy T in both. That is the
   paper's recipe; the report discusses what it means for the lag ablation.
4. **Features**: the NN's 7 raw channels above; PINN and PhysFeat add u·T, u², T − Ta,
   T(t) − T(t−Δ), T(t) − T(t−2Δ) (12). The lag ablation (section 5.3) keeps [t, T, u] plus, for
   the engineered variants, the instantaneous u·T, u², T − Ta.

The split is fixed: a seeded (``SPLIT_SEED``) shuffle of all rows, 20 % validation, 80 % training
pool. A *budget* is a fraction (``"3%"``) or a count (``"293"``) of the training pool, or a sweep
time (``"120s"``, ``"2min"``): the pool rows whose samples were all taken within that long from
the start of the sweep, i.e. what a sweep stopped then would have given (:func:`budget_rows`). A
fit draws a fraction or count budget from the pool with its own seed and carves its early-stopping *monitor*
rows out of the budget (:func:`monitor_split`), so the validation rows are never seen by a fit.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tecctl.errors import ConfigError, LogError

DECIMATE = 5
LAG_S = 0.5
SPLIT_SEED = 20260618
VAL_FRACTION = 0.2
MONITOR_FRACTION = 0.2
MIN_BUDGET = 40  # rows; the monitor gets >= 8 of them and the one-node fit >= 4
MIN_MONITOR = 8

RAW_FEATURES = ["t", "T", "u", "T_lag1", "u_lag1", "T_lag2", "u_lag2"]
PHYS_FEATURES = ["uT", "u2", "T_minus_Ta", "dT1", "dT2"]
NOLAG_RAW = ["t", "T", "u"]
NOLAG_PHYS = ["uT", "u2", "T_minus_Ta"]
VARIANTS = ("pinn", "physfeat", "nn")
# the columns a row is made of (what the control loop must supply to the numpy forward pass)
COLUMNS = ("t", "T", "u", "T_lag1", "u_lag1", "T_lag2", "u_lag2")


def feature_names(variant: str, lags: bool = True) -> list[str]:
    """The input channels of a variant, in order."""
    if variant not in VARIANTS:
        raise ConfigError(f"unknown model variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    raw = RAW_FEATURES if lags else NOLAG_RAW
    if variant == "nn":
        return list(raw)
    return list(raw) + (PHYS_FEATURES if lags else NOLAG_PHYS)


KNOWN_FEATURES = set(RAW_FEATURES) | set(PHYS_FEATURES)


def compute_features(names: Sequence[str], cols: Mapping[str, Any], t_amb: float) -> np.ndarray:
    """The feature matrix (n, len(names)) from row columns (arrays or scalars, broadcast)."""
    arrs = {k: np.asarray(cols[k], dtype=float) for k in COLUMNS if k in cols}
    out = []
    for name in names:
        if name in COLUMNS:
            v = arrs[name]
        elif name == "uT":
            v = arrs["u"] * arrs["T"]
        elif name == "u2":
            v = arrs["u"] * arrs["u"]
        elif name == "T_minus_Ta":
            v = arrs["T"] - t_amb
        elif name == "dT1":
            v = arrs["T"] - arrs["T_lag1"]
        elif name == "dT2":
            v = arrs["T"] - arrs["T_lag2"]
        else:
            raise ConfigError(f"unknown feature {name!r}")
        out.append(v)
    return np.stack(np.broadcast_arrays(*out), axis=-1)


@dataclass
class Dataset:
    """The decimated, lagged rows of a sweep. ``cols[name]`` has shape (n,)."""

    cols: dict[str, np.ndarray]
    y: np.ndarray  # dT/dt target from the noisy Tc (K/s)
    y_true: np.ndarray | None  # same stencil on the simulator's noise-free Tc
    run: np.ndarray  # run index of each row
    t_amb: float
    step_s: float  # decimated sample period (h)
    lag_steps: int
    source: dict[str, Any] = field(default_factory=dict)
    #: (n,) s from the start of the sweep until the last sample each row needs (the stencil's
    #: T(k+1)) has been taken and held for its period: a sweep that long has the row
    t_sweep: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.y)

    def features(self, names: Sequence[str], idx: np.ndarray | None = None) -> np.ndarray:
        cols = self.cols if idx is None else {k: v[idx] for k, v in self.cols.items()}
        return compute_features(names, cols, self.t_amb)

    def rows_hash(self, idx: np.ndarray) -> str:
        """sha256 of the rows a fit learns from (inputs + target, float64, in order)."""
        h = hashlib.sha256()
        for k in COLUMNS:
            h.update(np.ascontiguousarray(self.cols[k][idx], dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.y[idx], dtype=np.float64).tobytes())
        return h.hexdigest()


def log_t_amb(meta: Mapping[str, Any]) -> float:
    """Ambient temperature for T − Ta: the log's own record if any, else 25 °C."""
    for src in (meta, meta.get("device") or {}, (meta.get("device") or {}).get("plant") or {}):
        if isinstance(src, Mapping) and src.get("t_amb") is not None:
            try:
                return float(src["t_amb"])
            except (TypeError, ValueError):
                pass
    return 25.0


U_MODES = ("point", "mean")


def decimate_u(i_set: np.ndarray, decimate: int, mode: str) -> np.ndarray:
    """u at the decimated instants: the commanded current at the instant (``point``, the paper's
    plain decimation) or its mean over the decimated period it is held for (``mean``)."""
    if mode == "point":
        return i_set[::decimate]
    n = len(i_set)
    pad = (-n) % decimate
    blk = np.concatenate([i_set, np.full(pad, np.nan)]).reshape(-1, decimate)
    return np.nanmean(blk, axis=1)


def build_dataset(log: Any, decimate: int = DECIMATE, lag_s: float = LAG_S,
                  u_mode: str = "mean") -> Dataset:
    """Rows of a :class:`tecctl.log.SweepLog` (see the module docstring for the recipe)."""
    if u_mode not in U_MODES:
        raise ConfigError(f"unknown u decimation {u_mode!r}; choose one of {', '.join(U_MODES)}")
    period = log.period
    step = period * decimate
    lag_steps = round(lag_s / step)
    if lag_steps < 1 or abs(lag_steps * step - lag_s) > 1e-6 * max(lag_s, 1.0):
        raise ConfigError(f"lag {lag_s:g} s is not a multiple of the decimated period {step:g} s "
                          f"(log period {period:g} s × {decimate})")
    need = 2 * lag_steps  # first usable row index within a decimated run
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (*COLUMNS, "y", "y_true", "run",
                                                          "t_sweep")}
    truth = log.has_truth
    run_start = 0.0  # s from the sweep's start to this run's (runs follow each other)
    for r in log.runs():
        tc = r["tc_c"][::decimate]
        n = len(tc)
        offset, run_start = run_start, run_start + len(r["t_s"]) * period
        if n < need + 2:
            continue
        k = np.arange(need, n - 1)
        u = decimate_u(r["i_set_a"], decimate, u_mode)
        t = r["t_s"][::decimate]
        grad = np.gradient(tc, step)
        parts["t"].append(t[k])
        parts["T"].append(tc[k])
        parts["u"].append(u[k])
        parts["T_lag1"].append(tc[k - lag_steps])
        parts["u_lag1"].append(u[k - lag_steps])
        parts["T_lag2"].append(tc[k - 2 * lag_steps])
        parts["u_lag2"].append(u[k - 2 * lag_steps])
        parts["y"].append(grad[k])
        if truth:
            parts["y_true"].append(np.gradient(r["sim_tc_c"][::decimate], step)[k])
        parts["run"].append(r["run"][::decimate][k].astype(int))
        parts["t_sweep"].append(offset + (k + 1) * step + period)
    if not parts["y"]:
        raise LogError(f"{log.path}: no run is long enough for lagged features "
                       f"(need {(need + 2) * decimate} samples per run)")
    cat = {k: np.concatenate(v) for k, v in parts.items() if v}
    y_true = cat.get("y_true") if truth else None
    if y_true is not None and not np.all(np.isfinite(y_true)):
        y_true = None
    try:
        csv_sha = hashlib.sha256((log.path / "samples.csv").read_bytes()).hexdigest()
    except OSError:
        csv_sha = None
    source = {"log": str(log.path), "module": log.meta.get("module"),
              "preset": log.meta.get("preset"), "profile": log.meta.get("profile"),
              "samples_csv_sha256": csv_sha, "log_samples": log.n_samples, "u_mode": u_mode}
    return Dataset(cols={k: cat[k] for k in COLUMNS}, y=cat["y"], y_true=y_true,
                   run=cat["run"], t_amb=log_t_amb(log.meta), step_s=step, lag_steps=lag_steps,
                   source=source, t_sweep=cat["t_sweep"])


# ---- splits and budgets ------------------------------------------------------------------------

def train_val_split(n: int, seed: int = SPLIT_SEED, val_fraction: float = VAL_FRACTION
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The fixed split: (training pool, validation) row indices, disjoint, covering range(n)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_val = round(val_fraction * n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


_PCT = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*%\s*$")
_INT = re.compile(r"^\s*([0-9]+)\s*$")
_TIME = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*(s|min|h)\s*$")
_TIME_UNITS = {"s": 1.0, "min": 60.0, "h": 3600.0}


def parse_time_budget(spec: str | int | float) -> float | None:
    """The seconds of a sweep-time budget (``"120s"``, ``"2min"``, ``"1h"``), or None when
    ``spec`` is not one (a fraction or a count). :class:`ConfigError` for a zero time."""
    m = _TIME.match(str(spec))
    if m is None:
        return None
    seconds = float(m.group(1)) * _TIME_UNITS[m.group(2)]
    if not seconds > 0:
        raise ConfigError(f"budget {str(spec).strip()} must be a positive sweep time")
    return seconds


def parse_budget(spec: str | int | float, pool: int, pool_times: np.ndarray | None = None
                 ) -> int:
    """Rows a budget gives out of a training pool of ``pool`` rows.

    ``"3%"`` is a fraction of the pool (rounded, as the paper's 3 % of 9767 = 293); ``"293"`` (or
    an int) is a count. ``"100%"`` is the whole pool. ``"120s"`` is a sweep time: the pool rows
    whose ``pool_times`` (:attr:`Dataset.t_sweep` of the pool, (pool,)) are within it. Raises
    :class:`ConfigError` when the budget is malformed, exceeds the pool, or is below
    :data:`MIN_BUDGET`.
    """
    s = str(spec)
    m = _PCT.match(s)
    seconds = parse_time_budget(s)
    if seconds is not None:
        if pool_times is None:
            raise ConfigError(f"budget {s.strip()}: this sweep has no sample times to budget by")
        n = int(np.count_nonzero(np.asarray(pool_times) <= seconds))
    elif m:
        pct = float(m.group(1))
        if not 0.0 < pct <= 100.0:
            raise ConfigError(f"budget {s.strip()} must be in (0 %, 100 %]")
        n = round(pct / 100.0 * pool)
    elif _INT.match(s):
        n = int(s)
        if n > pool:
            raise ConfigError(f"budget {n} samples exceeds the training pool of {pool}")
    else:
        raise ConfigError(f"budget {s!r} is neither a percentage (3%), a sample count (293) nor "
                          "a sweep time (120s, 2min)")
    if n < MIN_BUDGET:
        raise ConfigError(f"budget {s.strip()} gives {n} samples, too few to train on: need at "
                          f"least {MIN_BUDGET} (the training pool has {pool})")
    return n


def select_budget(pool_idx: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` rows of the training pool drawn with the fit's seed (all of it when n == len)."""
    if n >= len(pool_idx):
        return np.sort(pool_idx)
    rng = np.random.default_rng([seed, 1])
    return np.sort(rng.choice(pool_idx, size=n, replace=False))


def budget_rows(ds: Dataset, pool_idx: np.ndarray, spec: str | int | float, seed: int
                ) -> np.ndarray:
    """The rows (sorted) a budget gives out of the training pool ``pool_idx``: a fraction or a
    count drawn with ``seed`` (:func:`select_budget`), or every pool row within a sweep time."""
    seconds = parse_time_budget(spec)
    if seconds is None:
        return select_budget(pool_idx, parse_budget(spec, len(pool_idx)), seed)
    times = None if ds.t_sweep is None else ds.t_sweep[pool_idx]
    parse_budget(spec, len(pool_idx), times)  # refuses one that gives too few rows
    assert times is not None
    return np.sort(pool_idx[times <= seconds])


def monitor_split(budget_idx: np.ndarray, seed: int, fraction: float = MONITOR_FRACTION
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(fit, monitor) rows: the early-stopping / LR-schedule monitor is ``fraction`` of the
    budget (at least :data:`MIN_MONITOR`), never the validation set."""
    n_mon = max(MIN_MONITOR, math.ceil(fraction * len(budget_idx)))
    perm = np.random.default_rng([seed, 2]).permutation(budget_idx)
    return np.sort(perm[n_mon:]), np.sort(perm[:n_mon])


@dataclass
class Normaliser:
    """z-score statistics of the input channels (computed on a fit's budget rows only)."""

    names: list[str]
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, names: Sequence[str], x: np.ndarray) -> Normaliser:
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        std = np.where(std > 1e-12, std, 1.0)
        return cls(list(names), mean, std)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std

    def to_dict(self) -> dict[str, Any]:
        return {"names": self.names, "mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normaliser:
        return cls(list(d["names"]), np.asarray(d["mean"], dtype=float),
                   np.asarray(d["std"], dtype=float))
