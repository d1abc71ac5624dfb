"""One simulated module as a board sees it: a plant of any family advanced in fixed steps under a
held current, with sensor noise, a heat load and an ambient that can change.

The ``sim`` driver and every emulated board (MeCom, ASCII, CAN) run this one implementation, so
they cannot drift apart: the same preset, serial, seed and command sequence give the same
trajectory and the same noise through either. :func:`build_module` is the one place a simulated
module is constructed from a preset name (tecctl's three-node presets or a foreign family,
:func:`tecctl.plant.factory.make_plant`) and serial.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.plant.factory import make_plant
from tecctl.plant.params import PlantParams, module_seed
from tecctl.plant.protocol import ModulePlant

if TYPE_CHECKING:
    from tecctl.plant.aging import Aging


class SimulatedModule:
    """A module plant on a host-independent timeline.

    :param plant: the module's plant (any :class:`~tecctl.plant.protocol.ModulePlant`).
    :param noise_k: standard deviation of the sensor noise (K); default the plant's own.
    :param seed: seeds the sensor noise, combined with the module ``serial`` so that two modules of
        one run draw different noise.
    :param t0: the timeline's start (s, on the caller's clock).
    :param sensor_offset_k: a fixed error (K) on every object reading (the ``sensor-offset``
        defect; the plant and its truth are untouched).
    :param aging: how the module ages (:mod:`tecctl.plant.aging`); None: it does not.
    :param hours: its operating hours at the start (the plant is built aged to them).
    """

    def __init__(self, plant: ModulePlant, *, noise_k: float | None = None, seed: int = 0,
                 serial: str | None = None, t0: float = 0.0,
                 sensor_offset_k: float = 0.0, aging: Aging | None = None,
                 hours: float = 0.0) -> None:
        self.plant = plant
        self.sensor_offset_k = sensor_offset_k
        self.aging = aging
        #: tecctl's three-node parameters; None for a foreign family, which has none
        self.params: PlantParams | None = getattr(plant, "params", None)
        #: the module as built (un-aged): what every aged parameter set is computed from
        self._fresh: Any = getattr(plant, "params", None) or getattr(plant, "network", None)
        self._fresh_q = float(plant.q_laser)
        self.hours = 0.0
        #: the hours at which the present heat-load baseline was set (see :meth:`set_heat_load`)
        self._anchor_h = 0.0
        if aging is not None:
            if self._fresh is None:
                raise ConfigError("aging needs a three-node or foreign-network plant")
            self.fast_forward(hours)
        self.noise_k = plant.noise_k if noise_k is None else noise_k
        self._rng = np.random.default_rng([seed, module_seed(serial or "")])
        self.t_plant = t0

    @property
    def dt(self) -> float:
        return self.plant.dt

    @property
    def q_laser(self) -> float:
        """The laser heat load (W)."""
        return float(self.plant.q_laser)

    @property
    def t_amb(self) -> float:
        return float(self.plant.t_amb)

    def advance(self, now: float, current: float) -> None:
        """Integrate up to ``now`` under ``current`` (A) held since the last call. The plant moves
        by the *nearest* whole number of periods: with a float period (0.1 s is not a multiple of
        0.01 s in binary) truncation would lose a period now and then; the remainder (under half
        a period either way) is carried, so the timeline never drifts from the clock."""
        n = round((now - self.t_plant) / self.plant.dt)
        if n > 0:
            self.plant.step(current, n * self.plant.dt)
            self.t_plant += n * self.plant.dt

    def resync(self, now: float) -> None:
        """Start the timeline afresh at ``now`` (the time in between is not simulated)."""
        self.t_plant = now

    def measure_tc(self) -> float:
        """The sensor's reading (°C): what the sensor sees plus one draw of sensor noise."""
        return (self.plant.measured_tc() + self.sensor_offset_k
                + self.noise_k * float(self._rng.standard_normal()))

    def truth(self, current: float) -> dict[str, float]:
        """The true state for scoring (``tc``, ``tm``, ``th``, ``q_load``, ``dtc_dt``)."""
        return self.plant.truth(current)

    def derivative(self, current: float) -> float:
        """True dT_c/dt (K/s) at the present state under ``current``."""
        return float(self.plant.truth(current)["dtc_dt"])

    def sink(self) -> float:
        """The hot side / heat-sink temperature (°C) a board reports beside the object's."""
        return float(self.plant.truth(0.0)["th"])

    def voltage(self, current: float) -> float:
        """Terminal voltage (V) under ``current``: I R + the Seebeck EMF across the module."""
        return float(self.plant.terminal_voltage(current))

    def set_heat_load(self, watts: float) -> None:
        """Set the laser heat load to ``watts`` as of the last :meth:`fast_forward` (or settle);
        the load the laser has gained by aging since then is added on top, so a run that reads the
        load once and sets ``base + disturbance`` every cycle keeps drifting with the hours."""
        self.plant.q_laser = watts + self._aged_q(self.hours) - self._aged_q(self._anchor_h)

    def _aged_q(self, hours: float) -> float:
        return 0.0 if self.aging is None else self._fresh_q * (self.aging.laser.factor(hours) - 1)

    def set_operating_hours(self, hours: float) -> None:
        """Age the module to ``hours`` while it runs: its state is kept, its parameters become
        those of :func:`tecctl.plant.aging.age_params` / ``age_network`` at ``hours`` (no-op
        without aging)."""
        if self.aging is None or hours == self.hours:
            return
        from tecctl.plant.aging import age_network, age_params

        new: Any
        if hasattr(self.plant, "params"):
            new = age_params(self._fresh, self.aging, hours)
        else:
            new = age_network(self._fresh, self.aging, hours)
        self.plant.set_parameters(new)  # type: ignore[attr-defined]
        self.plant.q_laser = float(self.plant.q_laser) + self._aged_q(hours) - self._aged_q(
            self.hours)
        self.hours = float(hours)
        if self.params is not None:
            self.params = self.plant.params  # type: ignore[attr-defined]

    def fast_forward(self, hours: float) -> None:
        """Jump the module to ``hours`` operating hours (between runs: the heat-load baseline
        a later run reads is the aged one)."""
        if not hours >= 0:
            raise ConfigError(f"operating hours must be >= 0, got {hours}")
        self.set_operating_hours(hours)
        self._anchor_h = self.hours

    def set_ambient(self, t_amb: float) -> None:
        self.plant.t_amb = t_amb

    def settle_at(self, tc: float) -> float:
        """Put the module in the steady state that holds the measured node at ``tc`` °C (under
        the present heat load and ambient); returns the holding current (A). ``ValueError`` where
        no current holds it. (A run starts here: the heat load it reads is the baseline from now.)"""
        self._anchor_h = self.hours
        try:
            return float(self.plant.settle(tc))
        except RuntimeError as exc:
            raise ValueError(str(exc)) from None

    def reset(self, tc: float) -> None:
        """At rest around a pinned measured node (where no current holds ``tc``)."""
        self.plant.reset(tc)

    def describe(self) -> dict[str, Any]:
        return self.plant.describe()


def build_module(preset: str | PlantParams, serial: str | None, *, spread: float = 0.10,
                 dt: float = 0.01, noise_k: float | None = None, seed: int = 0,
                 t0: float = 0.0, defect: str | None = None, aging: str | Aging | None = None,
                 hours: float = 0.0) -> SimulatedModule:
    """The simulated module ``serial`` of ``preset`` (a three-node preset or foreign family name,
    or explicit parameters; serial None: the nominal plant) — the one plant construction behind
    the ``sim`` driver and the emulated boards. ``defect`` breaks it on purpose
    (:mod:`tecctl.plant.defects`); ``aging`` ages it (:mod:`tecctl.plant.aging`, a profile name
    or an :class:`~tecctl.plant.aging.Aging`) from ``hours`` operating hours on. An unknown
    preset, defect or aging profile is a :class:`~tecctl.errors.ConfigError`."""
    from tecctl.plant.aging import get_aging
    from tecctl.plant.defects import SENSOR_DEFECTS, sensor_offset_k

    try:
        offset = sensor_offset_k(defect)
        profile = get_aging(aging)
        plant = make_plant(preset, serial, spread, dt,
                           defect=None if defect in SENSOR_DEFECTS else defect)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return SimulatedModule(plant, noise_k=noise_k, seed=seed, serial=serial, t0=t0,
                           sensor_offset_k=offset, aging=profile, hours=hours)
