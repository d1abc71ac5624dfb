"""What a simulated plant lets a run do beyond read and set_current: change the heat load or the
ambient, and settle the module at a temperature.

:class:`PlantControls` is the protocol; :class:`tecctl_drivers.sim.SimDriver` provides it, real
boards do not. A scenario with a heat-load or ambient disturbance requires it
(:func:`require_plant_controls`: a one-line ConfigError before anything runs, never a silently
skipped disturbance that is still scored); settling is used where a driver provides it, and a
board is pre-rolled at the initial setpoint instead.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from tecctl.control.scenarios import Scenario
from tecctl.errors import ConfigError

#: disturbance kinds only a plant with :class:`PlantControls` can apply
PLANT_DISTURBANCES = ("heat_load", "ambient")


class PlantEnvironment(Protocol):
    """The simulated plant's present environment (a :class:`~tecctl.plant.threenode.ThreeNodePlant`)."""

    q_laser: float  # W, the laser heat load on the cold node
    t_amb: float  # °C
    dt: float  # s, its integration period (the driver's sample period)


@runtime_checkable
class PlantControls(Protocol):
    """A driver whose plant the run may change (the simulator)."""

    plant: PlantEnvironment

    def set_heat_load(self, watts: float) -> None:
        """Set the laser heat load (W)."""

    def set_ambient(self, t_amb: float) -> None:
        """Set the ambient temperature (°C)."""

    def settle_at(self, tc: float) -> float:
        """Put the module in the steady state holding the cold side at ``tc`` °C; returns the
        holding current (A)."""


def plant_disturbances(scenario: Scenario) -> list[str]:
    """The kinds of ``scenario``'s disturbances that need :class:`PlantControls`."""
    return sorted({d.kind for d in scenario.disturbances if d.kind in PLANT_DISTURBANCES})


def require_plant_controls(scenario: Scenario, driver: object) -> PlantControls | None:
    """``driver`` as :class:`PlantControls` if it is one; None if it is not and ``scenario``
    does not need it; a ConfigError if the scenario changes the plant and the driver cannot."""
    if isinstance(driver, PlantControls):
        return driver
    needs = plant_disturbances(scenario)
    if needs:
        name = getattr(driver, "name", type(driver).__name__)
        raise ConfigError(f"scenario {scenario.name!r} changes the {' and '.join(needs)}, which "
                          f"only a simulated plant can do; driver {name!r} cannot (use --driver "
                          "sim, or a scenario without heat_load/ambient disturbances)")
    return None


@runtime_checkable
class AgingControls(Protocol):
    """A driver whose module can age during a run (the simulator, :mod:`tecctl.plant.aging`)."""

    @property
    def operating_hours(self) -> float:
        """The module's operating hours now."""

    def set_operating_hours(self, hours: float) -> None:
        """Age the module to ``hours``, keeping its state."""


#: how often (s of scenario time) a long hold moves the module's age: often enough that no step
#: of the drift is visible in the loop, rarely enough to cost nothing per cycle
AGING_UPDATE_S = 1.0


def require_aging(scenario: Scenario, driver: object) -> AgingControls | None:
    """``driver`` as :class:`AgingControls` when ``scenario`` ages the module (None when it does
    not); a ConfigError when it does and the driver cannot."""
    if not scenario.aging_hours_per_s:
        return None
    if isinstance(driver, AgingControls):
        return driver
    name = getattr(driver, "name", type(driver).__name__)
    raise ConfigError(f"scenario {scenario.name!r} ages the module ([aging]), which only a "
                      f"simulated plant can do; driver {name!r} cannot (use --driver sim)")
