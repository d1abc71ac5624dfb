"""The paper's one-node model (its equation 1) and its least-squares "parameter calibration".

In tecctl's sign convention (I > 0 heats the cold side) equation 1 reads

    C dT/dt = alpha I (T + 273.15) + 1/2 R I^2 + Q - (K + hA)(T - T_a)

Only ratios to C are identifiable from dT/dt, and K and hA only as their sum, so the model is
parametrised as

    dT/dt = a * I * T_K + r * I^2 + q - k * (T - T_a)

with a = alpha/C, r = R/(2C), q = Q/C, k = (K + hA)/C. The calibration is an ordinary linear
least-squares fit of these four on (T, I, dT/dt) samples; the fit sees only the samples it is
given (a 3 % budget calibrates on its 3 %).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tecctl.plant.params import KELVIN


@dataclass(frozen=True)
class OneNodeParams:
    a: float  # 1/(K·s·A)... alpha/C, (K/s) per (A·K)
    r: float  # R/(2C), (K/s)/A^2
    q: float  # Q/C, K/s
    k: float  # (K + hA)/C, 1/s
    t_amb: float = 25.0  # °C

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OneNodeParams:
        return cls(**{k: float(v) for k, v in d.items()})

    def as_array(self) -> np.ndarray:
        return np.array([self.a, self.r, self.q, self.k])


def onenode_features(t: np.ndarray, i: np.ndarray, t_amb: float) -> np.ndarray:
    """Regressors of the one-node model, shape (n, 4): [I*T_K, I^2, 1, -(T - T_a)]."""
    t = np.asarray(t, dtype=float)
    i = np.asarray(i, dtype=float)
    return np.stack([i * (t + KELVIN), i * i, np.ones_like(t), -(t - t_amb)], axis=-1)


def onenode_dtdt(p: OneNodeParams, t: Any, i: Any) -> Any:
    """dT/dt (K/s) of the one-node model; numpy arrays or floats (shape preserved)."""
    return p.a * i * (t + KELVIN) + p.r * i * i + p.q - p.k * (t - p.t_amb)


def calibrate_onenode(t: np.ndarray, i: np.ndarray, dtdt: np.ndarray, t_amb: float = 25.0
                      ) -> OneNodeParams:
    """Least-squares calibration of the one-node parameters on samples of shape (n,)."""
    x = onenode_features(t, i, t_amb)
    if len(x) < 4:
        raise ValueError(f"one-node calibration needs at least 4 samples, got {len(x)}")
    theta, *_ = np.linalg.lstsq(x, np.asarray(dtdt, dtype=float), rcond=None)
    return OneNodeParams(float(theta[0]), float(theta[1]), float(theta[2]), float(theta[3]), t_amb)


def torch_onenode(p: OneNodeParams, trainable: bool = False) -> Any:
    """The same model as a torch module ``f(T, I) -> dT/dt`` (T, I of shape (n,)), frozen by
    default (the paper's PINN base); ``trainable=True`` makes the four coefficients parameters."""
    import torch

    class OneNode(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            theta = torch.tensor([p.a, p.r, p.q, p.k], dtype=torch.float32)
            if trainable:
                self.theta = torch.nn.Parameter(theta)
            else:
                self.register_buffer("theta", theta)
            self.t_amb = float(p.t_amb)

        def forward(self, t: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
            a, r, q, k = self.theta
            return a * i * (t + KELVIN) + r * i * i + q - k * (t - self.t_amb)

    return OneNode()
