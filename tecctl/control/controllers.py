"""The controller interface (:class:`Controller`, :class:`Gains`, from
:mod:`tecctl.control.base`) and the paper's fixed-gain PIDs. Each controller takes the measurement, the board's actual current and ``dt``
explicitly (no clock reads), so it runs identically on the simulator and on hardware.

- ``pid``       the paper's fixed-gain PID (Kp 1.5, Ki 0.08, Kd 0.3, ±1.5 A)
- ``is-pid``    the same with integral separation (integrator only inside ±``band`` K)

The controllers built on this module register themselves in :mod:`tecctl.control.registry`
(the hybrids ``<variant>+pid`` in :mod:`tecctl.control.hybrid`, the estimator-fed ones in
:mod:`tecctl.control.estimated`, ``mpc`` in :mod:`tecctl.control.mpc`, ``autotuned-pid`` in
:mod:`tecctl.control.autotune`); this module imports none of them.
"""

from __future__ import annotations

from tecctl.control.base import Controller, Gains
from tecctl.control.pid import PID
from tecctl.control.registry import ControllerSpec, register

__all__ = ["Controller", "Gains", "PidController"]


class PidController(Controller):
    name = "pid"

    def __init__(self, gains: Gains | None = None, separation: bool = False) -> None:
        super().__init__()
        g = gains or Gains()
        self.pid = PID(g.kp, g.ki, g.kd, limit_a=g.limit_a,
                       separation_band_k=g.separation_band_k if separation else None)
        self.name = "is-pid" if separation else "pid"

    def reset(self, measurement: float, current: float) -> None:
        self.pid.reset(current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        u = float(self.pid.update(setpoint, measurement, dt))
        self.last = {"u_fb": u, "u_ff": 0.0, "alpha_ff": 0.0}
        return u


register(ControllerSpec("pid", frozenset(), lambda res, _state: PidController(res.gains),
                        "the paper's fixed-gain PID (Kp 1.5, Ki 0.08, Kd 0.3)"))
register(ControllerSpec("is-pid", frozenset(),
                        lambda res, _state: PidController(res.gains, separation=True),
                        "the paper's PID with integral separation"))
