"""One simulated module as a board sees it: a plant of any family advanced in fixed steps under a
held current, with sensor noise, a heat load and an ambient that can change.

The ``sim`` driver and every emulated board (MeCom, ASCII, CAN) run this one implementation, so
they cannot drift apart: the same preset, serial, seed and command sequence give the same
trajectory and the same noise through either. :func:`build_module` is the one place a simulated
module is constructed from a preset name (tecctl's three-node presets or a foreign family,
:func:`tecctl.plant.factory.make_plant`) and serial.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.plant.factory import make_plant
from tecctl.plant.params import PlantParams, module_seed
from tecctl.plant.protocol import ModulePlant


class SimulatedModule:
    """A module plant on a host-independent timeline.

    :param plant: the module's plant (any :class:`~tecctl.plant.protocol.ModulePlant`).
    :param noise_k: standard deviation of the sensor noise (K); default the plant's own.
    :param seed: seeds the sensor noise, combined with the module ``serial`` so that two modules of
        one run draw different noise.
    :param t0: the timeline's start (s, on the caller's clock).
    :param sensor_offset_k: a fixed error (K) on every object reading (the ``sensor-offset``
        defect; the plant and its truth are untouched).
    """

    def __init__(self, plant: ModulePlant, *, noise_k: float | None = None, seed: int = 0,
                 serial: str | None = None, t0: float = 0.0,
                 sensor_offset_k: float = 0.0) -> None:
        self.plant = plant
        self.sensor_offset_k = sensor_offset_k
        #: tecctl's three-node parameters; None for a foreign family, which has none
        self.params: PlantParams | None = getattr(plant, "params", None)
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
        self.plant.q_laser = watts

    def set_ambient(self, t_amb: float) -> None:
        self.plant.t_amb = t_amb

    def settle_at(self, tc: float) -> float:
        """Put the module in the steady state that holds the measured node at ``tc`` °C (under
        the present heat load and ambient); returns the holding current (A). ``ValueError`` where
        no current holds it."""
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
                 t0: float = 0.0, defect: str | None = None) -> SimulatedModule:
    """The simulated module ``serial`` of ``preset`` (a three-node preset or foreign family name,
    or explicit parameters; serial None: the nominal plant) — the one plant construction behind
    the ``sim`` driver and the emulated boards. ``defect`` breaks it on purpose
    (:mod:`tecctl.plant.defects`). An unknown preset or defect is a
    :class:`~tecctl.errors.ConfigError`."""
    from tecctl.plant.defects import SENSOR_DEFECTS, sensor_offset_k

    try:
        offset = sensor_offset_k(defect)
        plant = make_plant(preset, serial, spread, dt,
                           defect=None if defect in SENSOR_DEFECTS else defect)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return SimulatedModule(plant, noise_k=noise_k, seed=seed, serial=serial, t0=t0,
                           sensor_offset_k=offset)
