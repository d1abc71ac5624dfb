"""The foreign families: each a nominal :class:`~tecctl.plant.foreign.network.Network` derived from
the datasheet worked set of ``plant.md`` (RMT 1MD04-017-05: α 7.0 mV/K, R 1.07 Ω, K 0.016 W/K;
laser + submount ≈ 0.05 J/K, cold ceramic ≈ 0.03 J/K, hot ceramic + base ≈ 1.5 J/K; laser load
0.15 W; 25 °C ambient), with a structure or scale tecctl's three-node identification does not
assume, and a module spread of its own.

Unless a family says otherwise its laws are the "mild" ones below — not the Bi₂Te₃ quadratics
tecctl's presets use: Seebeck linear in T (+1.0e-3/K), resistance as (T/T0)^1.3, module
conduction +0.5e-3/K. The time constants quoted are those of the network linearised at rest
(zero current, 25 °C ambient, laser load on), checked in tests/test_foreign_plants.py.

Module spread (:func:`family_network`): a module is the nominal family with every heat capacity
and conductance scaled by an independent log-normal factor of log-sd ``spread``, the Seebeck
coefficient and resistance by one shared log-normal factor of log-sd ``spread/2`` (the same legs
set both) plus an independent one of ``spread/4`` on R, the laser load by log-sd ``spread/2`` and
a sensor lag by log-sd ``spread``; the generator is seeded by SHA-256 of ``family/serial``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from tecctl.plant.foreign import FAMILY_HELP
from tecctl.plant.foreign.network import Link, Network, Peltier, Sensor

ALPHA_V_PER_K = 7.0e-3
R_OHM = 1.07
K_W_PER_K = 0.016
MILD_LAWS = {"alpha_slope": 1.0e-3, "r_exponent": 1.3, "k_slope": 0.5e-3}


def _tec(cold: int, hot: int, **laws: float) -> Peltier:
    kw = {"alpha": ALPHA_V_PER_K, "r": R_OHM, "k": K_W_PER_K, **MILD_LAWS, **laws}
    return Peltier(cold=cold, hot=hot, **kw)


def junction_ceramic() -> Network:
    """Peltier cold junction on the TEC's cold ceramic, the laser (+ submount + thermistor) a
    separate, measured node hanging off it through a bond whose conductance falls with
    temperature (−2e-3/K, a softening epoxy); the package gas couples the laser and the ceramic to
    the lid (ambient). Nodes: laser 0.05 J/K, cold ceramic 0.04 J/K, hot ceramic + base 1.5 J/K.
    Time constants ≈ 0.144, 2.80, 4.66 s."""
    return Network(
        family="junction-ceramic", nodes=("laser", "cold_ceramic", "hot"),
        c=(0.05, 0.04, 1.5),
        links=(Link(0, 1, 0.15, slope=-2.0e-3), Link(0, None, 0.003), Link(1, None, 0.002),
               Link(2, None, 0.5, slope=1.0e-3)),
        tec=_tec(1, 2), sensor=Sensor(0), load=0, roles=(0, 1, 2))


def stray_path() -> Network:
    """The worked set's three nodes with a strong stray conduction path from the hot side to the
    laser node (bond wires and flex to the package base: 0.02 W/K, ten times the worked set's
    and more than the TEC's own 0.016 W/K), so part of what the TEC pumps flows straight back.
    Nodes: laser 0.05 J/K, cold ceramic 0.03 J/K (junction), hot 1.5 J/K.
    Time constants ≈ 0.090, 1.93, 3.45 s."""
    return Network(
        family="stray-path", nodes=("laser", "cold_ceramic", "hot"),
        c=(0.05, 0.03, 1.5),
        links=(Link(0, 1, 0.2), Link(2, 0, 0.02), Link(2, None, 0.5)),
        tec=_tec(1, 2), sensor=Sensor(0), load=0, roles=(0, 1, 2))


def four_node() -> Network:
    """A four-node chain: laser chip (0.008 J/K, the heat load) on a submount carrying the
    thermistor (0.04 J/K, the measured node, so the laser is not what is measured), the cold
    ceramic (0.03 J/K, junction), the hot ceramic + sink (1.5 J/K). Chip–submount 0.25 W/K,
    submount–ceramic 0.2 W/K, sink 0.5 W/K; the chip also loses 1 mW/K to the lid.
    Time constants ≈ 0.026, 0.092, 2.79, 5.03 s."""
    return Network(
        family="four-node", nodes=("chip", "submount", "cold_ceramic", "hot"),
        c=(0.008, 0.04, 0.03, 1.5),
        links=(Link(0, 1, 0.25), Link(1, 2, 0.2), Link(0, None, 0.001), Link(3, None, 0.5)),
        tec=_tec(2, 3), sensor=Sensor(1), load=0, roles=(0, 2, 3))


def lagged_sensor() -> Network:
    """The cold junction directly under the laser (0.06 J/K, heat load and junction together),
    the hot ceramic (0.3 J/K) on a package base (1.5 J/K) that the sink holds; the thermistor
    reads the laser node through its own first-order lag of 0.3 s and an ADC pipeline of 4
    periods (40 ms at 10 ms), on the measured value only.
    Time constants ≈ 0.302, 2.83, 4.10 s, and the sensor's 0.3 s."""
    return Network(
        family="lagged-sensor", nodes=("laser", "hot_ceramic", "base"),
        c=(0.06, 0.3, 1.5),
        links=(Link(0, None, 0.003), Link(1, 2, 0.8), Link(2, None, 0.5)),
        tec=_tec(0, 1), sensor=Sensor(0, lag_s=0.3, dead_steps=4), load=0, roles=(0, 0, 1))


def strong_tdep() -> Network:
    """The worked set's nodes with strongly temperature-dependent laws: Seebeck +5e-3/K (three
    times Bi₂Te₃'s slope), resistance as (T/T0)^3.5 (+47 % at 60 °C), module conduction
    +4e-3/K and a laser bond falling −4e-3/K. Nodes: laser 0.05, cold ceramic 0.03 (junction),
    hot 1.5 J/K. Time constants ≈ 0.094, 2.79, 4.76 s at rest (they move with the operating
    point)."""
    return Network(
        family="strong-tdep", nodes=("laser", "cold_ceramic", "hot"),
        c=(0.05, 0.03, 1.5),
        links=(Link(0, 1, 0.2, slope=-4.0e-3), Link(0, None, 0.002), Link(2, None, 0.5)),
        tec=_tec(1, 2, alpha_slope=5.0e-3, r_exponent=3.5, k_slope=4.0e-3),
        sensor=Sensor(0), load=0, roles=(0, 1, 2))


def heavy_mount() -> Network:
    """plant.md's slower, heavier package (laser + submount 0.4 J/K, cold ceramic 0.1 J/K,
    hot ceramic 3 J/K; laser–ceramic 0.3 W/K, hot–mount 0.6 W/K) on a copper mount of 25 J/K that
    reaches the ambient through 1.2 W/K, so the hot side drifts over tens of seconds.
    Time constants ≈ 0.258, 4.25, 21.8, 28.5 s."""
    return Network(
        family="heavy-mount", nodes=("laser", "cold_ceramic", "hot", "mount"),
        c=(0.4, 0.1, 3.0, 25.0),
        links=(Link(0, 1, 0.3), Link(0, None, 0.004), Link(2, 3, 0.6), Link(3, None, 1.2)),
        tec=_tec(1, 2), sensor=Sensor(0), load=0, roles=(0, 1, 2))


NOMINAL: dict[str, Callable[[], Network]] = {
    "junction-ceramic": junction_ceramic,
    "stray-path": stray_path,
    "four-node": four_node,
    "lagged-sensor": lagged_sensor,
    "strong-tdep": strong_tdep,
    "heavy-mount": heavy_mount,
}
assert tuple(NOMINAL) == tuple(FAMILY_HELP)

#: the time constants (s) each family's docstring states, at rest (tested against the network)
STATED_TIME_CONSTANTS_S: dict[str, tuple[float, ...]] = {
    "junction-ceramic": (0.144, 2.80, 4.66),
    "stray-path": (0.090, 1.93, 3.45),
    "four-node": (0.026, 0.092, 2.79, 5.03),
    "lagged-sensor": (0.302, 2.83, 4.10),
    "strong-tdep": (0.094, 2.79, 4.76),
    "heavy-mount": (0.258, 4.25, 21.8, 28.5),
}


def family_seed(family: str, serial: str) -> np.random.Generator:
    """A generator seeded by SHA-256 of ``family/serial`` (one module, one family)."""
    digest = hashlib.sha256(f"{family}/{serial}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "big"))


def family_network(family: str, serial: str | None = None, spread: float = 0.10) -> Network:
    """The module ``serial`` of ``family`` (the nominal network for None); see the module
    docstring for the spread. ValueError for an unknown family or a negative spread."""
    try:
        net = NOMINAL[family]()
    except KeyError:
        raise ValueError(f"unknown foreign family {family!r}; choose one of "
                         f"{', '.join(NOMINAL)}") from None
    if not spread >= 0:
        raise ValueError(f"spread must be >= 0, got {spread}")
    if not serial:
        return net
    rng = family_seed(family, serial)
    c = tuple(float(v) for v in np.asarray(net.c) * np.exp(spread * rng.standard_normal(net.n)))
    g = np.exp(spread * rng.standard_normal(len(net.links)))
    links = tuple(replace(ln, g=ln.g * float(f)) for ln, f in zip(net.links, g, strict=True))
    shared, own_r, own_k, own_q, own_lag = rng.standard_normal(5)
    tec = replace(net.tec, alpha=net.tec.alpha * float(np.exp(0.5 * spread * shared)),
                  r=net.tec.r * float(np.exp(0.5 * spread * shared + 0.25 * spread * own_r)),
                  k=net.tec.k * float(np.exp(spread * own_k)))
    sensor = replace(net.sensor, lag_s=net.sensor.lag_s * float(np.exp(spread * own_lag)))
    return replace(net, c=c, links=links, tec=tec, sensor=sensor,
                   q_laser=net.q_laser * float(np.exp(0.5 * spread * own_q)))
