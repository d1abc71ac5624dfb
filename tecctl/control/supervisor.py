"""An online supervisor: a controller wrapper that watches a closed loop and, when the loop goes
wrong, hands the TEC bumplessly to a safe PID for the rest of the run.

Composed like the estimator (do-mpc style: the wrapped controller knows nothing of it). Time is
the sum of the ``dt`` the loop passes in (no clock). The watches, each a stated rule:

- **error envelope**: after a setpoint change of size Δ, |e| may not exceed |Δ| +
  ``excursion_k`` (the loop heading away from both the old and the new setpoint); and once
  ``settle_allow_s`` have passed, |e| may not leave ``late_band_k``.
- **sustained oscillation**: ``osc_flips`` sign changes of e within ``osc_window_s``, each
  half-cycle between them reaching beyond ``osc_amp_k``.
- **innovation blow-up**: a controller that exposes its filter's normalised innovation
  (``last["nis_avg"]``) above ``nis_limit`` for ``nis_hold_s``.
- **runaway**: the current pinned at one end of its range for ``runaway_s`` while |e| grew.

On a trip the safe PID's integrator starts at the last current (bumpless), the event (time,
reason, from → to) is kept in :attr:`Supervisor.events` and the run continues on the PID.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from tecctl.control.base import Controller, Gains
from tecctl.control.controllers import PidController


@dataclass(frozen=True)
class SupervisorLimits:
    """The trip rules (K, s); see the module docstring.

    Set a priori when the supervisor was written, from the ±10 mK band, the scenarios' 2 K
    steps and the ±1.5 A limit, and not adjusted since: no module's closed loop chose them (the
    reports show what they cost: robustness.md's supervisor-switch notes per family)."""

    excursion_k: float = 0.5
    settle_allow_s: float = 60.0
    late_band_k: float = 0.05
    osc_flips: int = 8
    osc_window_s: float = 10.0
    osc_amp_k: float = 0.02
    nis_limit: float = 400.0
    nis_hold_s: float = 1.0
    runaway_s: float = 2.0
    limit_a: float = 1.5


class Supervisor(Controller):
    """Run ``inner`` under watch; on a trip switch to a PID with ``safe_gains`` (default: the
    paper's) for the rest of the run."""

    pinned_sign = 0.0

    def __init__(self, inner: Controller, safe_gains: Gains | None = None,
                 limits: SupervisorLimits = SupervisorLimits(), safe_name: str = "pid",
                 disturbance_windows: tuple[tuple[float, float], ...] = ()) -> None:
        super().__init__()
        self.inner, self.name = inner, inner.name
        self.safe = PidController(safe_gains)
        self.safe_name = safe_name
        self.limits = limits
        #: declared disturbances (start, end, s of run time): the late-band watch rests in them
        #: and for ``settle_allow_s`` after
        self.windows = disturbance_windows
        self.events: list[dict[str, Any]] = []
        self.active: Controller = inner

    def reset(self, measurement: float, current: float) -> None:
        self.inner.reset(measurement, current)
        self.active = self.inner
        self.events = []
        self.t = 0.0
        self.setpoint: float | None = None
        self.step_k = 0.0
        self.t_change = 0.0
        self.flips: deque[float] = deque()
        self.sign = 0.0
        self.half_peak = 0.0
        self.nis_since: float | None = None
        self.pinned_since: float | None = None
        self.pinned_e = 0.0

    def _check(self, setpoint: float, measurement: float, current: float) -> str | None:
        lim, e = self.limits, measurement - setpoint
        if self.setpoint is None or setpoint != self.setpoint:
            prev = measurement if self.setpoint is None else self.setpoint
            self.setpoint, self.step_k, self.t_change = setpoint, abs(setpoint - prev), self.t
            self.flips.clear()
        since = self.t - self.t_change
        if abs(e) > self.step_k + lim.excursion_k:
            return (f"error envelope: |e| {1e3 * abs(e):.0f} mK beyond the step "
                    f"{1e3 * self.step_k:.0f} mK + {1e3 * lim.excursion_k:.0f} mK")
        resting = any(a <= self.t <= b + lim.settle_allow_s for a, b in self.windows)
        if since > lim.settle_allow_s and abs(e) > lim.late_band_k and not resting:
            return (f"error envelope: |e| {1e3 * abs(e):.0f} mK > {1e3 * lim.late_band_k:.0f} mK "
                    f"{since:.1f} s after the setpoint change")
        s = math.copysign(1.0, e) if e != 0 else self.sign
        if s != self.sign and self.sign != 0.0:
            if self.half_peak > lim.osc_amp_k:
                self.flips.append(self.t)
            self.half_peak = 0.0
        self.sign = s
        self.half_peak = max(self.half_peak, abs(e))
        while self.flips and self.t - self.flips[0] > lim.osc_window_s:
            self.flips.popleft()
        if len(self.flips) >= lim.osc_flips:
            return (f"sustained oscillation: {len(self.flips)} sign changes beyond "
                    f"±{1e3 * lim.osc_amp_k:.0f} mK within {lim.osc_window_s:g} s")
        nis = self.inner.last.get("nis_avg")
        if nis is not None and nis > lim.nis_limit:
            self.nis_since = self.t if self.nis_since is None else self.nis_since
            if self.t - self.nis_since >= lim.nis_hold_s:
                return f"innovation blow-up: normalised innovation {nis:.0f} > {lim.nis_limit:g}"
        else:
            self.nis_since = None
        if abs(current) >= 0.98 * lim.limit_a:
            if self.pinned_since is None or math.copysign(1.0, current) != self.pinned_sign:
                self.pinned_since, self.pinned_sign, self.pinned_e = self.t, math.copysign(
                    1.0, current), abs(e)
            elif self.t - self.pinned_since >= lim.runaway_s and abs(e) > self.pinned_e:
                return (f"runaway: current pinned at {current:+.2f} A for "
                        f"{self.t - self.pinned_since:.1f} s while |e| grew to "
                        f"{1e3 * abs(e):.0f} mK")
        else:
            self.pinned_since = None
        return None

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        if self.active is self.inner:
            why = self._check(setpoint, measurement, current)
            if why is not None:
                self.safe.reset(measurement, current)  # the integrator holds the last current
                self.active = self.safe
                self.events.append({"t_s": round(self.t, 4), "reason": why,
                                    "from": self.inner.name, "to": self.safe_name})
        u = self.active.update(setpoint, measurement, current, dt)
        self.last = {**self.active.last, "supervisor_tripped": float(self.active is self.safe)}
        self.t += dt
        return u
