"""``tecctl control --adapt`` and the drift monitor beside any controller: a wrapper that feeds
each cycle's measurement and actual current to the adaptation (:mod:`tecctl.estimate.adapt`) and
the drift monitor (:mod:`tecctl.estimate.drift`) after the controller has computed its command.

The controller itself is untouched: the adaptation rebinds the coefficients of the surrogate
the controller holds (its ``SurrogateRateModel``'s predictor), so an accepted update is used from
the next cycle on. The time the observers take is measured apart (``observe_s``), so the cost
the adaptation adds to a cycle can be set beside the controller's own.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from tecctl.control.base import Controller


class Observed(Controller):
    """``inner`` with observers fed every cycle: an :class:`~tecctl.estimate.adapt.Adaptation`
    and/or a :class:`~tecctl.estimate.drift.DriftMonitor` (either may be None)."""

    def __init__(self, inner: Controller, adaptation: Any = None, monitor: Any = None,
                 max_cycles: int = 1 << 20) -> None:
        super().__init__()
        self.inner, self.adaptation, self.monitor = inner, adaptation, monitor
        self.name = inner.name
        self._observe = np.zeros(max_cycles)
        self._n = 0

    @property
    def last(self) -> dict[str, float]:
        return self.inner.last

    @last.setter
    def last(self, value: dict[str, float]) -> None:  # Controller.__init__ sets it
        pass

    @property
    def events(self) -> list[dict[str, Any]]:
        return list(getattr(self.inner, "events", []))

    def reset(self, measurement: float, current: float) -> None:
        self.inner.reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        u = self.inner.update(setpoint, measurement, current, dt)
        c0 = time.perf_counter()
        if self.adaptation is not None:
            self.adaptation.observe(measurement, current, dt)
        if self.monitor is not None:
            self.monitor.observe(measurement, current, dt)
        if self._n < len(self._observe):
            self._observe[self._n] = time.perf_counter() - c0
            self._n += 1
        return u

    @property
    def observe_s(self) -> np.ndarray:
        """Seconds the observers took in each cycle so far, shape (n_cycles,)."""
        return self._observe[: self._n]


def surrogate_of(ctrl: Controller) -> Any:
    """The closed-form surrogate a hybrid controller inverts (None for any other controller)."""
    from tecctl.control.hybrid import HybridController, SurrogateRateModel

    inner: Any = ctrl  # possibly under a Supervisor or a FilteredController
    while not isinstance(inner, HybridController) and getattr(inner, "inner", None) is not None:
        inner = inner.inner
    if isinstance(inner, HybridController) and isinstance(inner.model, SurrogateRateModel):
        p = inner.model.p
        if getattr(p, "variant", None) in ("arx", "arxk", "ridge"):
            return p
    return None
