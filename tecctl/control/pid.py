"""Discrete PID controller of the TEC current, the feedback path of every tecctl controller.

Control law, one call per period ``dt`` (the caller passes it: no clock is read here)::

    e  = r - y                                    error, K (positive -> heat -> positive current)
    P  = Kp * (b*r - y)                           setpoint-weighted proportional term
    D  = a*D - Kd*(1 - a)*(y - y_prev)/dt,   a = tau_d/(tau_d + dt)
                                                  derivative of the *measurement*, low-passed by a
                                                  first-order filter (backward Euler)
    v  = P + I + D                                unsaturated command
    u  = clamp(v, -u_max, +u_max)                 what is returned (A)
    I += Ki*e*dt + (u - v)*dt/Tt                  forward-Euler integral with back-calculation,
                                                  only while |e| < separation band (if set)
    I  = clamp(I, -u_max, +u_max)

Choices and why:

- **Derivative on measurement, filtered.** A setpoint step then moves only P (and slowly I); the
  derivative of the error would put ``Kd*ΔT/dt`` = 0.3*2/0.01 = 60 A into one period of a 2 K
  step. The filter keeps the 2 mK sensor noise (0.3 A·s/K * 2.8 mK / 10 ms ≈ 85 mA RMS raw) out
  of the current. Default ``tau_d = 0.02 s``: Td/10 for the paper's gains (Td = Kd/Kp = 0.2 s), a
  pole at 8 Hz, far above the loop's ~1 Hz bandwidth and below the 50 Hz Nyquist frequency of a
  100 Hz loop.
- **Bumpless start.** The first call only primes the derivative (D = 0, no difference against a
  made-up previous reading). :meth:`PID.reset` takes the initial integrator value ``u0``: starting
  a loop that already holds its setpoint with ``u0`` = the holding current gives no transient at
  all, instead of the integrator having to wind up from zero through Ki (Kp/Ki ≈ 19 s with the
  paper's gains).
- **Anti-windup by back-calculation** (Åström & Hägglund): while the output is clamped the
  integrator is pulled toward the value that just un-saturates it, with tracking time constant
  ``Tt`` (default sqrt(Ti*Td), their rule of thumb, ≈ 1.9 s for the paper's gains; Ti = Kp/Ki when
  Kd = 0). The integrator is in addition hard-limited to the output range, so it can never by
  itself demand more than the actuator gives.
- **Integral separation** (``separation_band_k``, the paper's IS-PID): the integrator neither
  accumulates nor back-calculates while |e| >= band, so a large transient is driven by P and D
  alone and the integrator takes over near the setpoint.
- **Setpoint weight** ``b`` on the proportional term: b < 1 softens the proportional kick of a
  setpoint step (less overshoot) without changing the disturbance response; b = 1 is the textbook
  PID. The derivative always has weight 0 (on measurement) and the integral weight 1 (no offset).

The controller works elementwise on numpy arrays as well as on floats (the state takes the
shape of the first inputs), so one object can drive a :class:`~tecctl.plant.threenode.PlantBatch`
of candidate plants in a tuning search. For floats it returns a Python float.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: the seed paper's fixed gains (section 4.3): A/K, A/(K·s), A·s/K
PAPER_KP = 1.5
PAPER_KI = 0.08
PAPER_KD = 0.3
#: the drive's current range (A), the paper's ±1.5 A
DEFAULT_LIMIT_A = 1.5


def _out(x: Any) -> Any:
    return float(x) if np.ndim(x) == 0 else x


class PID:
    """Discrete PID with filtered derivative on measurement, back-calculation anti-windup,
    optional integral separation and setpoint weighting. See the module docstring for the law.

    :param kp: proportional gain, A/K. Sets the stiffness: the current per kelvin of error.
    :param ki: integral gain, A/(K·s). Removes the steady-state offset the heat load and the
        ambient impose; Kp/Ki is the integral time Ti (s).
    :param kd: derivative gain, A·s/K, acting on the measurement only. Damps the fast cold node.
    :param limit_a: symmetric output limit, A (the drive's range). Clamping here, not only in the
        driver, is what lets the anti-windup know the output saturated.
    :param derivative_tau_s: time constant (s) of the first-order derivative filter; 0 disables
        the filter (raw backward difference).
    :param tracking_time_s: back-calculation time constant Tt (s); None picks sqrt(Ti*Td)
        (Ti when Kd = 0); ``math.inf`` disables back-calculation (only the hard integrator clamp
        remains).
    :param separation_band_k: integral separation band (K): the integrator is frozen while
        |error| >= band. None (default) integrates always (plain PID).
    :param setpoint_weight: weight b of the setpoint in the proportional term.
    :param integrator: initial integrator value (A); see :meth:`reset`.
    """

    def __init__(self, kp: float = PAPER_KP, ki: float = PAPER_KI, kd: float = PAPER_KD, *,
                 limit_a: float = DEFAULT_LIMIT_A, derivative_tau_s: float = 0.02,
                 tracking_time_s: float | None = None, separation_band_k: float | None = None,
                 setpoint_weight: float = 1.0, integrator: Any = 0.0) -> None:
        if not (limit_a > 0 and math.isfinite(limit_a)):
            raise ValueError(f"limit_a must be a positive number of amperes, got {limit_a}")
        if kp < 0 or ki < 0 or kd < 0:
            raise ValueError("PID gains must be non-negative (the sign convention makes them so)")
        if derivative_tau_s < 0:
            raise ValueError("derivative_tau_s must be >= 0")
        if separation_band_k is not None and separation_band_k <= 0:
            raise ValueError("separation_band_k must be positive (or None to disable)")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.limit_a = float(limit_a)
        self.derivative_tau_s = float(derivative_tau_s)
        if tracking_time_s is None:
            if ki > 0:
                ti = kp / ki if kp > 0 else 1.0 / ki
                tracking_time_s = math.sqrt(ti * kd / kp) if kd > 0 and kp > 0 else ti
            else:
                tracking_time_s = math.inf
        if not tracking_time_s > 0:
            raise ValueError("tracking_time_s must be positive")
        self.tracking_time_s = float(tracking_time_s)
        self.separation_band_k = separation_band_k
        self.setpoint_weight = float(setpoint_weight)
        self.reset(integrator)

    def reset(self, u0: Any = 0.0) -> None:
        """Forget the past and set the integrator to ``u0`` (A, clamped to the limit).

        For a bumpless start, pass the current the loop is already driving (e.g. the holding
        current of the present setpoint); the next call is then treated as the first one: it
        primes the derivative without a kick.
        """
        self.integrator: Any = np.clip(u0, -self.limit_a, self.limit_a)
        if np.ndim(self.integrator) == 0:
            self.integrator = float(self.integrator)
        self.derivative: Any = 0.0
        self._y_prev: Any = None
        #: last terms, for logging and tests
        self.last: dict[str, Any] = {}

    def update(self, setpoint: Any, measurement: Any, dt: float) -> Any:
        """One control period: the current (A) to apply for the next ``dt`` seconds."""
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if isinstance(measurement, float) and isinstance(setpoint, float | int):
            return self._update_scalar(float(setpoint), measurement, dt)
        r, y = setpoint, measurement
        e = r - y
        p = self.kp * (self.setpoint_weight * r - y)
        if self._y_prev is None:
            d = 0.0 * y
        else:
            a = self.derivative_tau_s / (self.derivative_tau_s + dt)
            d = a * self.derivative - self.kd * (1.0 - a) * (y - self._y_prev) / dt
        self.derivative = d
        self._y_prev = y
        i_used = self.integrator
        v = p + i_used + d
        u = np.clip(v, -self.limit_a, self.limit_a)
        di = self.ki * e * dt
        if math.isfinite(self.tracking_time_s):
            di = di + (u - v) * (dt / self.tracking_time_s)
        if self.separation_band_k is not None:
            di = np.where(np.abs(e) < self.separation_band_k, di, 0.0)
        self.integrator = _out(np.clip(self.integrator + di, -self.limit_a, self.limit_a))
        self.last = {"p": _out(p), "i": i_used, "d": _out(d), "e": _out(e)}
        return _out(u)

    def _update_scalar(self, r: float, y: float, dt: float) -> float:
        """The same law as :meth:`update` in Python floats (one control loop: no numpy call
        overhead at 100 Hz). Kept line for line with the array path; tested equal."""
        e = r - y
        p = self.kp * (self.setpoint_weight * r - y)
        if self._y_prev is None:
            d = 0.0
        else:
            a = self.derivative_tau_s / (self.derivative_tau_s + dt)
            d = a * float(self.derivative) - self.kd * (1.0 - a) * (y - float(self._y_prev)) / dt
        self.derivative = d
        self._y_prev = y
        i_used = float(self.integrator)
        v = p + i_used + d
        lim = self.limit_a
        u = min(max(v, -lim), lim)
        di = self.ki * e * dt
        if math.isfinite(self.tracking_time_s):
            di += (u - v) * (dt / self.tracking_time_s)
        if self.separation_band_k is not None and abs(e) >= self.separation_band_k:
            di = 0.0
        self.integrator = min(max(i_used + di, -lim), lim)
        self.last = {"p": p, "i": i_used, "d": d, "e": e}
        return u
