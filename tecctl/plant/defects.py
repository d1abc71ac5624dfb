"""Deliberately broken modules: one named defect applied to a simulated module of any family.

Acceptance must reject these (``benchmarks/acceptance_bench.py`` measures that it does)::

    weak-sink      half the conductance of the hot side's path to the ambient (a poor heat-sink
                   joint): three-node ``g_ha``; on a foreign network every link among the hot-side
                   nodes (those reached from the TEC's hot junction without crossing its cold
                   side) and from them to the ambient
    sensor-offset  the object sensor reads +0.5 K (the plant is untouched; the reading is not)
    high-r         doubled TEC resistance (a cracked leg or a bad solder joint)
    weak-bond      half the cold-side bond: three-node ``g_cm``; on a foreign network the link from
                   the measured node to the TEC's cold junction (a ValueError where there is
                   none: the sensor on the junction itself, as in lagged-sensor)

Each defect changes what it names and nothing else (tests/test_acceptance_defects.py).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tecctl.plant.foreign.network import Network
    from tecctl.plant.params import PlantParams

DEFECT_HELP: dict[str, str] = {
    "weak-sink": "half the hot-side-to-ambient conductance",
    "sensor-offset": "the object sensor reads +0.5 K",
    "high-r": "doubled TEC resistance",
    "weak-bond": "half the cold-side bond conductance",
}
DEFECTS: tuple[str, ...] = tuple(DEFECT_HELP)
#: what ``sensor-offset`` adds to the object reading (K)
SENSOR_OFFSET_K = 0.5
#: the defects that live in the reading, not in the plant (applied by SimulatedModule)
SENSOR_DEFECTS = frozenset({"sensor-offset"})


def check_defect(defect: str | None) -> None:
    """ValueError for a name that is not a defect (None: a healthy module)."""
    if defect is not None and defect not in DEFECT_HELP:
        raise ValueError(f"unknown defect {defect!r}; choose one of {', '.join(DEFECTS)}")


def sensor_offset_k(defect: str | None) -> float:
    """The offset (K) ``defect`` puts on the object reading: 0 for every plant defect."""
    check_defect(defect)
    return SENSOR_OFFSET_K if defect == "sensor-offset" else 0.0


def defect_params(params: PlantParams, defect: str | None) -> PlantParams:
    """Three-node parameters with ``defect`` applied (a sensor defect leaves them as they are)."""
    check_defect(defect)
    if defect == "weak-sink":
        return replace(params, g_ha=0.5 * params.g_ha)
    if defect == "high-r":
        return replace(params, r_ref=2.0 * params.r_ref)
    if defect == "weak-bond":
        return replace(params, g_cm=0.5 * params.g_cm)
    return params


def hot_side_nodes(net: Network) -> set[int]:
    """The nodes reached from the TEC's hot junction through links that avoid the cold side (the
    TEC's cold junction, the sensor's node and the heat-load node)."""
    cold = {net.tec.cold, net.sensor.node, net.load}
    seen, todo = {net.tec.hot}, [net.tec.hot]
    while todo:
        k = todo.pop()
        for ln in net.links:
            if ln.b is None:
                continue
            other = ln.b if ln.a == k else ln.a if ln.b == k else None
            if other is not None and other not in cold and other not in seen:
                seen.add(other)
                todo.append(other)
    return seen


def defect_network(net: Network, defect: str | None) -> Network:
    """A foreign network with ``defect`` applied (a sensor defect leaves it as it is)."""
    check_defect(defect)
    if defect == "high-r":
        return replace(net, tec=replace(net.tec, r=2.0 * net.tec.r))
    if defect == "weak-sink":
        hot = hot_side_nodes(net)

        def on_hot_path(a: int, b: int | None) -> bool:
            return a in hot and (b is None or b in hot)

        links = tuple(replace(ln, g=0.5 * ln.g) if on_hot_path(ln.a, ln.b) else ln
                      for ln in net.links)
        if links == net.links:
            raise ValueError(f"{net.family}: no hot-side path to the ambient to weaken")
        return replace(net, links=links)
    if defect == "weak-bond":
        s, j = net.sensor.node, net.tec.cold
        if s == j:
            raise ValueError(f"{net.family}: the sensor sits on the TEC's cold junction; "
                             "there is no cold-side bond to weaken")
        direct = [k for k, ln in enumerate(net.links) if {ln.a, ln.b} == {s, j}]
        if not direct:
            raise ValueError(f"{net.family}: no direct bond from the sensor's node to the TEC")
        k = direct[0]
        links = tuple(replace(ln, g=0.5 * ln.g) if i == k else ln
                      for i, ln in enumerate(net.links))
        return replace(net, links=links)
    return net
