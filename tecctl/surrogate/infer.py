"""numpy-only forward pass of a saved surrogate (for the 100 Hz control loop).

No torch import: the weights come from the safetensors file through its numpy reader. Every
method is vectorised over a batch (arrays broadcast), so a bisection over candidate currents can
evaluate all candidates in one call::

    s = NumpySurrogate.load("models/SN0001")
    dtdt = s.dtdt(t=0.0, T=25.0, u=np.linspace(-1.5, 1.5, 31), T_lag1=25.0, u_lag1=0.0,
                  T_lag2=25.0, u_lag2=0.0)

Inputs follow the training rows (``meta["u_mode"]``, default ``mean``): T values are readings at
t, t−0.5 s, t−1 s; u is the mean current over the 0.5 s period starting at t (the candidate
current to hold), u_lag1 / u_lag2 the mean currents over [t−0.5, t) and [t−1, t−0.5).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.plant.onenode import OneNodeParams, onenode_dtdt
from tecctl.surrogate.artifact import Artifact, load_artifact, load_model
from tecctl.surrogate.efficient_model import EfficientModel
from tecctl.surrogate.features import COLUMNS, compute_features
from tecctl.surrogate.predictor import Predictor
from tecctl.surrogate.schema import EFFICIENT_VARIANTS, NET, Dense

__all__ = ["NumpySurrogate", "Predictor", "load_predictor"]

# Features that change with the candidate current at a fixed state, and every feature the fast
# grid path knows (anything else falls back to the generic path).
_U_DEPENDENT = {"u", "uT", "u2"}
_KNOWN_FEATURES = _U_DEPENDENT | {"t", "T", "T_lag1", "u_lag1", "T_lag2", "u_lag2", "T_minus_Ta",
                                  "dT1", "dT2"}


def _act(name: str | None) -> Any:
    if name is None:
        return lambda h: h
    if name == "tanh":
        return np.tanh
    raise ValueError(f"unknown activation {name!r}")


class NumpySurrogate:
    """The paper's variants in numpy, built from :data:`~tecctl.surrogate.schema.NET` and a
    loaded artifact. Weights are kept as (in, out) matrices; the normalisation ``_mean``,
    ``_std`` are (d,). Implements :class:`~tecctl.surrogate.predictor.Predictor`."""

    def __init__(self, art: Artifact) -> None:
        self.meta = art.meta
        self.path = art.path
        self.variant = art.variant
        self.features = art.features
        self.t_amb = float(art.meta["t_amb"])
        norm = art.meta["normalisation"]
        self._mean = np.asarray(norm["mean"], dtype=float)
        self._std = np.asarray(norm["std"], dtype=float)
        self._w = {k: np.ascontiguousarray(art.arrays[f"{k}.weight"].astype(float).T)
                   for k in NET.layers}
        self._b = {k: art.arrays[f"{k}.bias"].astype(float) for k in NET.layers}
        phys = art.meta.get("physics")
        self.physics = OneNodeParams.from_dict(phys) if phys is not None else None
        # float32 copies with the z-scoring folded into the first layer, for :meth:`dtdt_grid`
        first = NET.layers[0]
        w_in = self._w[first] / self._std[:, None]
        self._w32 = {k: v.astype(np.float32) for k, v in self._w.items()}
        self._b32 = {k: v.astype(np.float32) for k, v in self._b.items()}
        self._w32[first] = w_in.astype(np.float32)
        self._b32[first] = (self._b[first] - self._mean @ w_in).astype(np.float32)
        self._u_cols = {name: j for j, name in enumerate(self.features)
                        if name in _U_DEPENDENT}
        self._fast = set(self.features) <= _KNOWN_FEATURES
        self._grid_x: np.ndarray | None = None

    @classmethod
    def load(cls, path: str | Path, expect_features: list[str] | None = None) -> NumpySurrogate:
        return cls(load_model(path, expect_features))

    def correction(self, x_raw: np.ndarray) -> np.ndarray:
        """g(x) for raw (un-normalised) feature rows of shape (..., d)."""
        z = (np.asarray(x_raw, dtype=float) - self._mean) / self._std
        return self._forward(z, self._w, self._b)[..., 0]

    @staticmethod
    def _forward(h: np.ndarray, w: dict[str, np.ndarray], b: dict[str, np.ndarray]
                 ) -> np.ndarray:
        """The net's stages on z-scored rows ``h`` (..., d) -> (..., 1); ``w[layer]`` is
        (in, out), ``b[layer]`` (out,)."""
        for stage in NET.stages:
            if isinstance(stage, Dense):
                h = _act(stage.activation)(h @ w[stage.name] + b[stage.name])
                continue
            act = _act(stage.activation)
            first, second = stage.names
            h = h + act(act(h @ w[first] + b[first]) @ w[second] + b[second])
        return h

    def base(self, T: Any, u: Any) -> np.ndarray:
        if self.physics is None:
            return np.zeros(np.broadcast(np.asarray(T), np.asarray(u)).shape)
        return np.asarray(onenode_dtdt(self.physics, np.asarray(T, dtype=float),
                                       np.asarray(u, dtype=float)))

    def predict(self, cols: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(dT/dt, correction) in K/s for row columns t, T, u, T_lag1, u_lag1, T_lag2, u_lag2
        (arrays or scalars, broadcast; the lagged ones only if the model uses lags)."""
        x = compute_features(self.features, cols, self.t_amb)
        g = self.correction(x)
        T = np.broadcast_to(np.asarray(cols["T"], dtype=float), g.shape)
        u = np.broadcast_to(np.asarray(cols["u"], dtype=float), g.shape)
        return self.base(T, u) + g, g

    @property
    def lag_s(self) -> float:
        return float(self.meta["lag_s"])

    @property
    def u_mode(self) -> str:
        """``mean``: u inputs are mean currents over 0.5 s periods; ``point``: instantaneous."""
        return str(self.meta.get("u_mode", "point"))

    def predict_raw(self, rows: np.ndarray) -> np.ndarray:
        """dT/dt for raw rows [t, T, u, T_lag1, u_lag1, T_lag2, u_lag2] of shape (n, 7)."""
        r = np.asarray(rows, dtype=float)
        return self.predict({k: r[..., j] for j, k in enumerate(COLUMNS)})[0]

    def dtdt(self, t: Any, T: Any, u: Any, T_lag1: Any = None, u_lag1: Any = None,
             T_lag2: Any = None, u_lag2: Any = None) -> np.ndarray:
        cols = {"t": t, "T": T, "u": u}
        for k, v in (("T_lag1", T_lag1), ("u_lag1", u_lag1), ("T_lag2", T_lag2),
                     ("u_lag2", u_lag2)):
            if v is not None:
                cols[k] = v
        return self.predict(cols)[0]

    def dtdt_grid(self, u: np.ndarray, t: float, T: float, T_lag1: float | None = None,
                  u_lag1: float | None = None, T_lag2: float | None = None,
                  u_lag2: float | None = None) -> np.ndarray:
        """dT/dt (K/s) for many candidate currents ``u`` (shape (n,)) at one state — the control
        loop's inner call. The state's features are computed once and only the u-dependent
        columns are filled per candidate; the network runs in float32 with the z-scoring folded
        into its first layer (equal to :meth:`dtdt` within float32 rounding, ~1e-6 K/s, tested)."""
        u = np.asarray(u, dtype=float)
        if not self._fast:
            return self.dtdt(t, T, u, T_lag1, u_lag1, T_lag2, u_lag2)
        vals = {"t": t, "T": T, "u": 0.0, "T_lag1": T_lag1, "u_lag1": u_lag1, "T_lag2": T_lag2,
                "u_lag2": u_lag2, "uT": 0.0, "u2": 0.0, "T_minus_Ta": T - self.t_amb,
                "dT1": None if T_lag1 is None else T - T_lag1,
                "dT2": None if T_lag2 is None else T - T_lag2}
        row = [vals[name] for name in self.features]
        if any(v is None for v in row):
            raise ValueError(f"model needs lag inputs {self.features}")
        x = self._grid_x
        if x is None or x.shape[0] != len(u):
            x = self._grid_x = np.empty((len(u), len(self.features)), dtype=np.float32)
        x[:] = row
        for name, j in self._u_cols.items():
            x[:, j] = u if name == "u" else (u * T if name == "uT" else u * u)
        g = self._forward(x, self._w32, self._b32)[:, 0].astype(float)
        if self.physics is None:
            return g
        return np.asarray(onenode_dtdt(self.physics, T, u)) + g


def load_predictor(path: str | Path, expect_features: list[str] | None = None) -> Predictor:
    """A saved model's numpy predictor: a :class:`NumpySurrogate` for the paper's variants, an
    :class:`~tecctl.surrogate.efficient_model.EfficientModel` for ``arxk`` / ``arx`` / ``ridge``
    (the directory validated once, by :func:`~tecctl.surrogate.artifact.load_artifact`)."""
    art = load_artifact(path, expect_features)
    if art.variant in EFFICIENT_VARIANTS:
        return EfficientModel.from_artifact(art)
    return NumpySurrogate(art)
