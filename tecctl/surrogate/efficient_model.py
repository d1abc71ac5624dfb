"""The closed-form surrogates' model math (``arx`` / ``ridge`` / ``arxk``; numpy only).

dT/dt = w · ((φ(x) − μ) / σ) + k(z(x), C) · α: a ridge on physical regressors φ (see
:data:`~tecctl.surrogate.schema.BASE_FEATURES`), plus for ``arxk`` an RBF kernel correction on the
z-scored :data:`~tecctl.surrogate.schema.KERNEL_INPUTS`. Fitting is in :mod:`.efficient_fit`, the
artifact in :mod:`.artifact`; :meth:`EfficientModel.from_artifact` builds a model from a loaded
(already validated) artifact.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.surrogate.features import COLUMNS
from tecctl.surrogate.schema import KERNEL_INPUTS

if TYPE_CHECKING:
    from tecctl.surrogate.artifact import Artifact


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


@dataclass
class EfficientModel:
    """A fitted ``arx`` / ``ridge`` / ``arxk`` model; :meth:`predict` is the one inference path
    (the same code serves training-time predictions and the loaded artifact).

    Arrays: ``base_mean``, ``base_std``, ``coef`` (n_regressors,); ``kernel["mean"]``,
    ``kernel["std"]`` (6,), ``kernel["centers"]`` (n_centers, 6) z-scored, ``kernel["alpha"]``
    (n_centers,). Implements :class:`~tecctl.surrogate.predictor.Predictor`.
    """

    variant: str
    base_names: list[str]
    t_amb: float
    base_mean: np.ndarray
    base_std: np.ndarray
    coef: np.ndarray
    kernel: dict[str, Any] | None = None  # mean, std, centers, alpha, length_scale, lam
    lag_s: float = 0.5
    meta: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_artifact(cls, art: Artifact) -> EfficientModel:
        """The model of a loaded artifact (:func:`~tecctl.surrogate.artifact.load_artifact` has
        checked its regressors, shapes, finiteness and positive std)."""
        meta, arrays = art.meta, art.arrays
        base = meta["base"]
        kernel = None
        if art.variant == "arxk":
            k = meta["kernel"]
            kernel = {"mean": np.asarray(k["mean"], dtype=float),
                      "std": np.asarray(k["std"], dtype=float),
                      "centers": arrays["kernel.centers"].astype(float),
                      "alpha": arrays["kernel.alpha"].astype(float),
                      "length_scale": float(k["length_scale"]), "lam": float(k["lam"])}
        return cls(variant=art.variant, base_names=list(base["regressors"]),
                   t_amb=float(meta["t_amb"]), base_mean=np.asarray(base["mean"], dtype=float),
                   base_std=np.asarray(base["std"], dtype=float),
                   coef=arrays["base.coef"].astype(float), kernel=kernel,
                   lag_s=float(meta["lag_s"]), meta=meta)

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
