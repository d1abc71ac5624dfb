"""Injected time. Loops, drivers and controllers never read the wall clock themselves: they are
handed a clock, so the same loop runs a board in real time and the simulator as fast as possible,
and tests never sleep."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds since the clock started."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t``."""
        ...


class MonotonicClock:
    """Real time on the monotonic clock (what hardware runs on)."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t: float) -> None:
        # Sleep most of the way, then spin briefly: time.sleep alone overshoots by ~0.1-1 ms,
        # which is a tenth of a 100 Hz period.
        while True:
            remaining = t - self.now()
            if remaining <= 0:
                return
            if remaining > 0.002:
                time.sleep(remaining - 0.0015)


class VirtualClock:
    """Simulated time: ``sleep_until`` jumps instantly. The simulator integrates up to ``now()``."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = start

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self._t = t

    def advance(self, dt: float) -> None:
        self._t += dt
