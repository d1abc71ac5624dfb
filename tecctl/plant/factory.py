"""Build the simulated module of any preset: tecctl's three-node presets or a foreign family.

:func:`make_plant` is what the ``sim`` driver and the board emulators construct their plant with;
everything they then ask of it goes through :class:`tecctl.plant.protocol.ModulePlant`.
"""

from __future__ import annotations

from typing import Any

from tecctl.plant.foreign import FAMILY_HELP, is_foreign
from tecctl.plant.params import PRESET_HELP, PlantParams, module_params
from tecctl.plant.protocol import ModulePlant
from tecctl.plant.states import settled_state
from tecctl.plant.threenode import PlantState, ThreeNodePlant


def preset_names() -> list[str]:
    """Every name ``--preset`` takes: the three-node presets, then the foreign families."""
    return [*PRESET_HELP, *FAMILY_HELP]


class ThreeNodeModule(ThreeNodePlant):
    """tecctl's :class:`ThreeNodePlant` behind :class:`ModulePlant`: the measured node is T_c,
    and every call is the one the ``sim`` driver made before this interface (same numbers)."""

    def __init__(self, params: PlantParams, dt: float = 0.01) -> None:
        super().__init__(params, dt=dt)
        self.noise_k = params.noise_k

    def measured_tc(self) -> float:
        return self.state.tc

    def truth(self, current: float) -> dict[str, float]:
        s = self.state
        return {"tc": s.tc, "tm": s.tm, "th": s.th, "q_load": self.q_laser,
                "dtc_dt": self.derivative(current)}

    def settle(self, tc: float) -> float:
        s = settled_state(self.params, tc, self.q_laser, self.t_amb)
        if not bool(s.ok):
            raise ValueError(f"no current within the holding bracket keeps the cold side at {tc} °C")
        self.state = PlantState(float(tc), float(s.tm), float(s.th))
        return float(s.current)

    def terminal_voltage(self, current: float) -> float:
        s, p = self.state, self.params
        tj = s.tc if p.junction == "c" else s.tm
        return float(current * p.resistance(s.th) + p.alpha(s.th) * (s.th - tj))

    def describe(self) -> dict[str, Any]:
        return self.params.to_dict()

    def set_parameters(self, params: PlantParams) -> None:
        """Carry on from the present state with new parameters (an aging module,
        :mod:`tecctl.plant.aging`); the live heat load and ambient are left as they are."""
        from tecctl.plant.dynamics import make_rhs, make_stepper

        self.params = params
        self._step = make_stepper(params, self.dt)
        self._rhs = make_rhs(params)

    def snapshot(self) -> tuple[PlantState, float, float, float]:
        # PlantState is replaced, never mutated, by step(), so holding it is a copy
        return (self.state, self.time, self.q_laser, self.t_amb)

    def restore(self, snapshot: tuple[PlantState, float, float, float]) -> None:
        self.state, self.time, self.q_laser, self.t_amb = snapshot


def make_plant(preset: str | PlantParams, module: str | None = None, spread: float = 0.10,
               dt: float = 0.01, defect: str | None = None) -> ModulePlant:
    """The plant of ``module`` (a serial; None: the nominal plant) of ``preset``: a three-node
    preset name or explicit :class:`PlantParams` (tecctl's model, ``module_params`` spread), or a
    foreign family name (:mod:`tecctl.plant.foreign`, its own spread). ValueError for an unknown
    name. ``defect`` breaks the module (:mod:`tecctl.plant.defects`); a sensor defect is the
    reading's, applied by :class:`tecctl.plant.module.SimulatedModule`, not here (ValueError)."""
    from tecctl.plant.defects import SENSOR_DEFECTS, check_defect, defect_network, defect_params

    check_defect(defect)
    if defect in SENSOR_DEFECTS:
        raise ValueError(f"defect {defect!r} is the sensor's: build_module applies it")
    if is_foreign(preset):
        from tecctl.plant.foreign.families import family_network
        from tecctl.plant.foreign.network import ForeignPlant

        assert isinstance(preset, str)
        return ForeignPlant(defect_network(family_network(preset, module, spread), defect), dt=dt)
    if isinstance(preset, str) and preset not in PRESET_HELP:
        raise ValueError(f"unknown plant preset {preset!r}; choose one of "
                         f"{', '.join(preset_names())}")
    return ThreeNodeModule(defect_params(module_params(preset, module, spread), defect), dt=dt)
