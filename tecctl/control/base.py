"""The controller interface and PID gains: the bottom of :mod:`tecctl.control` (it imports no
controller and not the registry, so every module above, the registry included, may use it)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from tecctl.control.pid import PAPER_KD, PAPER_KI, PAPER_KP


class Controller(ABC):
    """One control law. :meth:`update` returns the current (A) to hold for the next ``dt``."""

    name = "abstract"

    def __init__(self) -> None:
        #: diagnostics of the last update (u_ff, u_fb, alpha_ff, …), logged by the loop
        self.last: dict[str, float] = {}

    @abstractmethod
    def reset(self, measurement: float, current: float) -> None:
        """Bumpless start: the loop is at ``measurement`` °C driving ``current`` A."""

    @abstractmethod
    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        """``current`` is the board's actual current during the last period (A)."""


@dataclass
class Gains:
    kp: float = PAPER_KP
    ki: float = PAPER_KI
    kd: float = PAPER_KD
    limit_a: float = 1.5
    separation_band_k: float = 0.5
