"""Runaway protection: a watch every driver runs on every reading, in every loop (sweep, tune,
closed loop), beside the Tc window of :class:`~tecctl.driver.Limits`.

The window stops a laser that is already too hot; this stops a loop that is heading there — a
module wired the wrong way round, a sensor that no longer sees the module, a failed heat sink —
while the temperature is still far from the window. Each rule is a stated physical fact about a
healthy module (the numbers are :class:`RunawayLimits`; README "Safety"):

- **moving against a saturated current**: with the command pinned at one end of the current
  limit for ``against_s``, the cold side cannot move the other way by more than ``against_k``
  over that time (at full current a healthy module's cold side follows the current's sign
  within a few tenths of a second, on every preset and foreign family, a lagged sensor
  included). Reversed leads, or a failed heat sink that lets the hot side drag the cold side up
  while the loop cools at full current, break it. Needs no setpoint: it watches sweeps too.
- **not responding to a saturated current**: in a loop that regulates to a setpoint (the loop
  declares it, :meth:`~tecctl.driver.Driver.set_target`), with the command pinned toward the
  setpoint for ``stall_s``, the cold side must move at least ``stall_k`` toward it. A sensor that
  reads a constant (disconnected, or off the module) breaks it — so does a setpoint the module
  cannot reach at the current limit, which is no run to continue at full current either.
- **dT/dt beyond a physical limit**: no module moves its cold side faster than
  ``max_rate_k_s`` (the fastest plant tecctl knows, the lagged-sensor family's laser node, peaks
  at ~73 K/s at ±1.5 A from rest at 0-75 °C); a reading that does is a sensor jump, not heat.
  Measured over at least ``rate_span_s`` so sensor noise does not count.

A trip is the window's: the driver disables the output and raises
:class:`~tecctl.errors.LimitTrip` (exit 4), and the command keeps the log with the reason.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class RunawayLimits:
    """The runaway rules' constants (see the module docstring): seconds, kelvin, K/s."""

    #: a command at or beyond this fraction of the current limit counts as saturated
    pinned_fraction: float = 0.98
    against_s: float = 0.5
    against_k: float = 0.2
    stall_s: float = 3.0
    stall_k: float = 0.02
    max_rate_k_s: float = 100.0
    rate_span_s: float = 0.1

    def describe(self) -> str:
        return (f"stop when the current is saturated for {self.against_s:g} s while the cold side "
                f"moves {self.against_k:g} K the other way, or saturated toward the setpoint for "
                f"{self.stall_s:g} s with less than {1e3 * self.stall_k:g} mK of progress, or when "
                f"|dT/dt| exceeds {self.max_rate_k_s:g} K/s")


class RunawayGuard:
    """The watch of one driver. Feed it every reading with the command held since the previous
    one (:meth:`observe`); it returns the reason for a trip, or None. :meth:`reset` whenever the
    module's state may jump on purpose (a simulator's new run) or the output goes off.

    :param limit_a: the driver's current limit (A); "saturated" is relative to it.
    """

    def __init__(self, limit_a: float, limits: RunawayLimits | None = None) -> None:
        self.limit_a = limit_a
        self.limits = limits or RunawayLimits()
        self.reset()

    def reset(self) -> None:
        self._recent: deque[tuple[float, float]] = deque()
        self._pinned: deque[tuple[float, float]] = deque()
        self._pin_sign = 0.0
        self._pin_since = 0.0

    def observe(self, t: float, tc: float, command_a: float, target_c: float | None
                ) -> str | None:
        """One reading ``tc`` (°C) at ``t`` (s) under ``command_a`` (A, tecctl's sign: positive
        heats); ``target_c`` the setpoint of the loop, None when it has none (a sweep)."""
        lim = self.limits
        why = self._rate(t, tc)
        if why is not None:
            return why
        pinned = abs(command_a) >= lim.pinned_fraction * self.limit_a
        sign = math.copysign(1.0, command_a) if pinned else 0.0
        if sign != self._pin_sign:
            self._pinned.clear()
            self._pin_sign, self._pin_since = sign, t
        if not pinned:
            return None
        self._pinned.append((t, tc))
        keep = max(lim.against_s, lim.stall_s)
        while len(self._pinned) > 1 and self._pinned[1][0] <= t - keep:
            self._pinned.popleft()
        ref = self._reference(t - lim.against_s)
        if ref is not None and sign * (tc - ref) < -lim.against_k:
            return (f"runaway: current saturated at {command_a:+.2f} A for "
                    f"{t - self._pin_since:.1f} s while the cold side moved "
                    f"{abs(tc - ref):.2f} K the other way (reversed TEC leads, or a failed heat "
                    f"sink?)")
        if target_c is not None and sign * (target_c - tc) > 0:
            ref = self._reference(t - lim.stall_s)
            if ref is not None and sign * (tc - ref) < lim.stall_k:
                return (f"runaway: current saturated at {command_a:+.2f} A toward the "
                        f"{target_c:.3f} °C setpoint for {t - self._pin_since:.1f} s while the "
                        f"cold side moved {1e3 * sign * (tc - ref):+.0f} mK toward it (a sensor "
                        f"that does not see the module, or a setpoint out of reach)")
        return None

    def _reference(self, t_ref: float) -> float | None:
        """The pinned stretch's latest reading at or before ``t_ref``; None if it is younger."""
        out = None
        for t, tc in self._pinned:
            if t > t_ref:
                break
            out = tc
        return out

    def _rate(self, t: float, tc: float) -> str | None:
        span = self.limits.rate_span_s
        self._recent.append((t, tc))
        while len(self._recent) > 1 and self._recent[1][0] <= t - span:
            self._recent.popleft()
        t0, tc0 = self._recent[0]
        if t - t0 >= span:
            rate = (tc - tc0) / (t - t0)
            if abs(rate) > self.limits.max_rate_k_s:
                return (f"runaway: the cold side moved {tc - tc0:+.2f} K in {t - t0:.2f} s "
                        f"({rate:+.0f} K/s, beyond the {self.limits.max_rate_k_s:g} K/s no "
                        f"module can do: a sensor fault?)")
        return None
