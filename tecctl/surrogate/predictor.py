"""The numpy predictor interface every saved model offers the control loop and the benchmarks.

:class:`~tecctl.surrogate.infer.NumpySurrogate` (the paper's variants) and
:class:`~tecctl.surrogate.efficient_model.EfficientModel` (``arxk`` / ``arx`` / ``ridge``)
implement it; :func:`tecctl.surrogate.infer.load_predictor` returns one. Inputs are row columns
(see :data:`~tecctl.surrogate.features.COLUMNS`): T readings at t, t−Δ, t−2Δ and the currents u
held over the period starting at each (period means when ``u_mode`` is ``mean``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Predictor(Protocol):
    @property
    def variant(self) -> str:
        """The model kind (``pinn``, ``physfeat``, ``nn``, ``arxk``, ``arx``, ``ridge``)."""
        ...

    @property
    def lag_s(self) -> float:
        """Δ between the lagged inputs, s (0.5 for every model ``tecctl fit`` writes)."""
        ...

    @property
    def u_mode(self) -> str:
        """``mean``: u inputs are mean currents over Δ periods; ``point``: instantaneous."""
        ...

    @property
    def meta(self) -> dict[str, Any]:
        """The artifact's ``meta.json`` (``target_stencil``, budget, metrics, ...)."""
        ...

    def predict(self, cols: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """(dT/dt, correction) in K/s for row columns (arrays or scalars, broadcast)."""
        ...

    def dtdt(self, t: Any, T: Any, u: Any, T_lag1: Any = None, u_lag1: Any = None,
             T_lag2: Any = None, u_lag2: Any = None) -> np.ndarray:
        """dT/dt (K/s), broadcast over the inputs."""
        ...

    def dtdt_grid(self, u: np.ndarray, t: float, T: float, T_lag1: float | None = None,
                  u_lag1: float | None = None, T_lag2: float | None = None,
                  u_lag2: float | None = None) -> np.ndarray:
        """dT/dt (K/s) for candidate currents ``u`` (n,) at one state: the control loop's call."""
        ...

    def predict_raw(self, rows: np.ndarray) -> np.ndarray:
        """dT/dt (K/s) for raw rows (n, 7) ordered as :data:`~tecctl.surrogate.features.COLUMNS`."""
        ...
