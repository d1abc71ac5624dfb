"""Three-node plant parameters, presets and module-to-module spread.

Current sign convention (the one place it is defined): **a positive TEC current heats the cold side
(the laser)**. The controllers' output is that current, so a positive temperature error (setpoint
above the measurement) gives a positive current with positive gains. In the paper's notation this
is its control signal u (its I = −u).

Temperatures are in °C at every interface; the Peltier terms use absolute temperature internally.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import numpy as np

from tecctl.errors import ConfigError

KELVIN = 273.15

# Bi2Te3 per-leg Seebeck and resistivity fits (Xuan et al., Cryogenics 2002), T in kelvin.
# Only their *shape* is used: a preset scales them to its own alpha/R at the reference temperature.
SEEBECK_FIT = (2.2224e-5, 9.306e-7, -9.905e-10)
RESISTIVITY_FIT = (5.112e-7, 1.634e-8, 6.279e-11)
T_REF_K = 300.0


def _poly(c: tuple[float, float, float], t_k: float) -> float:
    return c[0] + c[1] * t_k + c[2] * t_k * t_k


@dataclass(frozen=True)
class PlantParams:
    """Lumped three-node TEC package.

    Nodes: ``c`` cold side (laser + submount + thermistor, the only measured node), ``m`` the
    intermediate / ceramic node, ``h`` the hot side (hot ceramic + package base). The cold Peltier
    junction sits on ``junction`` ("c" as in the paper's plant, "m" when the TEC's cold ceramic is
    its own node and the laser hangs off it); the hot junction is always on ``h``.
    """

    c_c: float  # J/K
    c_m: float  # J/K
    c_h: float  # J/K
    g_cm: float  # W/K, cold node <-> middle node
    g_mh: float  # W/K, middle node <-> hot node
    g_ch: float  # W/K, stray cold <-> hot
    g_ha: float  # W/K, hot node <-> ambient (heat sink)
    g_ca: float  # W/K, cold node <-> ambient (convection, usually tiny)
    alpha_ref: float  # V/K, module Seebeck coefficient at T_REF_K
    r_ref: float  # ohm, module resistance at T_REF_K
    q_laser: float  # W, laser heat load on the cold node
    t_amb: float  # °C
    junction: Literal["c", "m"] = "c"
    noise_k: float = 0.002  # K, Gaussian sensor noise on the measured cold side
    # quadratic T-dependence of alpha and R: value(T) = ref * (1 + k1*(T-Tref) + k2*(T-Tref)^2)
    alpha_k1: float = 0.0
    alpha_k2: float = 0.0
    r_k1: float = 0.0
    r_k2: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlantParams:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown plant parameters: {sorted(unknown)}")
        return cls(**d)

    def alpha(self, t_c: Any) -> Any:
        """Seebeck coefficient (V/K) at temperature ``t_c`` (°C); floats or arrays."""
        x = t_c + (KELVIN - T_REF_K)
        return self.alpha_ref * (1.0 + self.alpha_k1 * x + self.alpha_k2 * x * x)

    def resistance(self, t_c: Any) -> Any:
        """Electrical resistance (ohm) at temperature ``t_c`` (°C); floats or arrays."""
        x = t_c + (KELVIN - T_REF_K)
        return self.r_ref * (1.0 + self.r_k1 * x + self.r_k2 * x * x)


def _normalised_quadratic(c: tuple[float, float, float]) -> tuple[float, float]:
    """(k1, k2) so that fit(T)/fit(Tref) = 1 + k1 (T-Tref) + k2 (T-Tref)^2."""
    ref = _poly(c, T_REF_K)
    k1 = (c[1] + 2 * c[2] * T_REF_K) / ref
    k2 = c[2] / ref
    return k1, k2


ALPHA_K1, ALPHA_K2 = _normalised_quadratic(SEEBECK_FIT)
R_K1, R_K2 = _normalised_quadratic(RESISTIVITY_FIT)

# `butterfly`: the datasheet-grounded worked set of plant.md (RMT 1MD04-017-05, 14-pin package).
BUTTERFLY = PlantParams(
    c_c=0.05, c_m=0.03, c_h=1.5,
    g_cm=0.2, g_mh=0.016, g_ch=0.002, g_ha=0.5, g_ca=0.0,
    alpha_ref=7.0e-3, r_ref=1.07, q_laser=0.15, t_amb=25.0, junction="m",
    alpha_k1=ALPHA_K1, alpha_k2=ALPHA_K2, r_k1=R_K1, r_k2=R_K2,
)

# `paper`: tuned toward the seed paper's own plant (Peltier on the cold and hot nodes, passive
# middle node) so that its fixed-gain PID (Kp 1.5 A/K, Ki 0.08 A/(K·s), Kd 0.3 A·s/K, ±1.5 A,
# 100 Hz, 2 mK noise) comes near its step row (Table 4: settling 18.3 s, overshoot 160 mK, SS error
# 8.2 mK) — two of its three figures. On a 25 -> 27 °C step from a bumpless steady start
# (tecctl.control.pid.PID defaults; benchmarks/tune_paper_preset.py): settling into ±40 mK (2 %)
# ≈ 21 s and SS error (mean |e| over the last 10 s of 60 s) ≈ 7 mK, both inside ±30 %; there is
# no overshoot (the response creeps up from below on the slow integral, Kp/Ki ≈ 19 s) and ±10 mK
# is reached only at the end of the run. No plant of this topology found gives the 160 mK
# without the loop ringing on the derivative (cold node under ~0.17 J/K). Time constants ≈ 0.4,
# 1.6, 5.5 s. Found by a vectorised random search (benchmarks/tune_paper_preset.py).
PAPER = PlantParams(
    c_c=0.35, c_m=2.0, c_h=7.1,
    g_cm=0.104, g_mh=3.5, g_ch=0.0023, g_ha=1.67, g_ca=0.112,
    alpha_ref=7.0e-3, r_ref=1.07, q_laser=0.15, t_amb=25.0, junction="c",
    alpha_k1=ALPHA_K1, alpha_k2=ALPHA_K2, r_k1=R_K1, r_k2=R_K2,
)

PRESETS: dict[str, PlantParams] = {"butterfly": BUTTERFLY, "paper": PAPER}
PRESET_HELP = {
    "butterfly": "datasheet-grounded 14-pin butterfly package (plant.md worked set)",
    "paper": "tuned toward the seed paper's plant and its PID step row",
}

# Parameters that differ from module to module; the junction, ambient and noise are properties
# of the line, not of the module.
SPREAD_FIELDS = ("c_c", "c_m", "c_h", "g_cm", "g_mh", "g_ch", "g_ha", "alpha_ref", "r_ref",
                 "q_laser")


class ForeignPresetError(ConfigError, ValueError):
    """A three-node parameter set was asked of a foreign family: a ValueError to the code that
    builds plants, one clear error line at the CLI."""


def get_preset(name: str) -> PlantParams:
    try:
        return PRESETS[name]
    except KeyError:
        from tecctl.plant.foreign import is_foreign

        if is_foreign(name):  # a foreign family has no three-node parameters to hand out
            raise ForeignPresetError(f"preset {name!r} is a foreign plant family (tecctl.plant.foreign), "
                             f"not a three-node model; three-node presets: "
                             f"{sorted(PRESETS)}") from None
        raise ValueError(f"unknown plant preset {name!r}; choose one of {sorted(PRESETS)}") from None


def prior_preset(name: str | None, default: str = "butterfly") -> str:
    """The three-node preset to identify a sweep of preset ``name`` from: ``default`` where there
    is none or it names a foreign family (treated as a real board, which comes with no preset
    name), else ``name`` (an unknown name stays an error for :func:`get_preset`)."""
    from tecctl.plant.foreign import is_foreign

    return default if not name or is_foreign(name) else name


def module_seed(serial: str) -> int:
    """A stable 64-bit seed from a module serial number (Python's hash() is salted per process)."""
    return int.from_bytes(hashlib.sha256(serial.encode()).digest()[:8], "little")


def module_params(preset: str | PlantParams, serial: str | None, spread: float = 0.10) -> PlantParams:
    """The plant of one module: the preset with a reproducible ±``spread`` uniform spread of its
    physical parameters seeded by the serial number. ``serial=None`` gives the nominal preset."""
    base = get_preset(preset) if isinstance(preset, str) else preset
    if not serial:
        return base
    rng = np.random.default_rng(module_seed(serial))
    factors = rng.uniform(1.0 - spread, 1.0 + spread, size=len(SPREAD_FIELDS))
    return replace(base, **{k: getattr(base, k) * float(f) for k, f in zip(SPREAD_FIELDS, factors,
                                                                            strict=True)})
