"""Aging of a simulated module over its operating hours: contact conductances creep down, the TEC's
resistance rises and its Seebeck coefficient falls, the laser's heat load rises as its efficiency
falls — each on a stated trajectory, applied to a module of any family (tecctl's three-node
parameters or a foreign :class:`~tecctl.plant.foreign.network.Network`).

A :class:`Trajectory` is the relative change of one quantity as a function of operating hours
``h``: ``factor(h) = 1 + change * shape(h / horizon_h)`` with ``shape`` one of

    linear      x                      (electromigration-like, steady)
    sqrt        sqrt(x)                (diffusion-limited creep: fast first, then slower)
    quadratic   x²                     (wear-out that accelerates: the laser's efficiency)

clipped at ``x = 1`` beyond the horizon (the stated end point is where the drift stops being
simulated, not a physical limit). :class:`Aging` holds one trajectory per quantity. Where it
acts (the same rule as :mod:`tecctl.plant.defects` uses for its weak-bond / weak-sink):

* ``contact`` — every solid interface of the heat path: three-node ``g_cm`` (the cold-side bond),
  ``g_mh`` (through the module) and ``g_ha`` (the sink joint); on a foreign network every link
  between two nodes and every hot-side link to the ambient. Gas / stray paths (three-node
  ``g_ch``, ``g_ca``; a foreign cold node's path to the lid) are left as they are.
* ``r`` — the TEC's resistance (``r_ref``; the network's ``tec.r``).
* ``alpha`` — its Seebeck coefficient (``alpha_ref``; ``tec.alpha``).
* ``laser`` — the laser heat load (``q_laser``), as a factor on the load the module started with.

Named profiles (:data:`PROFILES`, ``--aging NAME``), all reaching their stated end at
:data:`HORIZON_H` = 20 000 operating hours (about 2.3 years on): ``contact-creep``,
``electrical``, ``laser-wear`` and ``combined`` (the issue's strongest: −30 % contact, +20 % R,
−5 % α, +20 % laser load). :func:`threshold_hours` gives the hour at which a profile's largest
relative change crosses a given size (the benchmark's "drift crossed its threshold").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from tecctl.plant.foreign.network import Network
    from tecctl.plant.params import PlantParams

Shape = Literal["linear", "sqrt", "quadratic"]
SHAPES: tuple[str, ...] = ("linear", "sqrt", "quadratic")
#: operating hours at which every named profile reaches its stated change
HORIZON_H = 20_000.0
#: the quantities an :class:`Aging` moves
QUANTITIES = ("contact", "r", "alpha", "laser")


@dataclass(frozen=True)
class Trajectory:
    """Relative change of one quantity over operating hours.

    :param change: the relative change reached at ``horizon_h`` (−0.3: down 30 %).
    :param shape: how it gets there (see the module docstring).
    :param horizon_h: operating hours at which ``change`` is reached; it holds beyond.
    """

    change: float = 0.0
    shape: Shape = "linear"
    horizon_h: float = HORIZON_H

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"aging shape {self.shape!r}: choose one of {', '.join(SHAPES)}")
        if not self.horizon_h > 0:
            raise ValueError(f"aging horizon must be > 0 h, got {self.horizon_h}")
        if not self.change > -1.0:
            raise ValueError(f"aging change must be > -100 %, got {self.change}")

    def factor(self, hours: float) -> float:
        """The multiplier at ``hours`` operating hours (1 at 0 h)."""
        if not hours >= 0:
            raise ValueError(f"operating hours must be >= 0, got {hours}")
        x = min(1.0, hours / self.horizon_h)
        s = x if self.shape == "linear" else math.sqrt(x) if self.shape == "sqrt" else x * x
        return 1.0 + self.change * s

    def hours_to(self, fraction: float) -> float:
        """The hours at which ``|factor - 1|`` first reaches ``fraction`` (inf if never)."""
        if self.change == 0 or fraction > abs(self.change):
            return math.inf
        x = fraction / abs(self.change)
        s = x if self.shape == "linear" else x * x if self.shape == "sqrt" else math.sqrt(x)
        return s * self.horizon_h


@dataclass(frozen=True)
class Aging:
    """One trajectory per quantity (see the module docstring for where each acts)."""

    name: str = "custom"
    contact: Trajectory = field(default_factory=Trajectory)
    r: Trajectory = field(default_factory=Trajectory)
    alpha: Trajectory = field(default_factory=Trajectory)
    laser: Trajectory = field(default_factory=Trajectory)

    def factors(self, hours: float) -> dict[str, float]:
        """Multiplier of each quantity at ``hours``: keys :data:`QUANTITIES`."""
        return {q: getattr(self, q).factor(hours) for q in QUANTITIES}

    @property
    def is_null(self) -> bool:
        return all(getattr(self, q).change == 0 for q in QUANTITIES)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, **{q: {"change": getattr(self, q).change,
                                          "shape": getattr(self, q).shape,
                                          "horizon_h": getattr(self, q).horizon_h}
                                      for q in QUANTITIES}}


PROFILES: dict[str, Aging] = {
    "none": Aging("none"),
    "contact-creep": Aging("contact-creep", contact=Trajectory(-0.30, "sqrt")),
    "electrical": Aging("electrical", r=Trajectory(0.20, "linear"),
                        alpha=Trajectory(-0.05, "linear")),
    "laser-wear": Aging("laser-wear", laser=Trajectory(0.20, "quadratic")),
    "combined": Aging("combined", contact=Trajectory(-0.30, "sqrt"),
                      r=Trajectory(0.20, "linear"), alpha=Trajectory(-0.05, "linear"),
                      laser=Trajectory(0.20, "quadratic")),
}
PROFILE_HELP = {
    "none": "no aging",
    "contact-creep": "contact conductances -30 % (sqrt law) at 20 kh",
    "electrical": "TEC resistance +20 %, Seebeck -5 % (linear) at 20 kh",
    "laser-wear": "laser heat load +20 % (accelerating, quadratic) at 20 kh",
    "combined": "all of them: -30 % contact, +20 % R, -5 % alpha, +20 % laser load at 20 kh",
}


def get_aging(name: str | Aging | None) -> Aging | None:
    """The named profile (None and ``none``: no aging); ValueError for an unknown name."""
    if name is None or isinstance(name, Aging):
        return None if name is None or name.is_null else name
    try:
        profile = PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown aging profile {name!r}; choose one of "
                         f"{', '.join(PROFILES)}") from None
    return None if profile.is_null else profile


def threshold_hours(aging: Aging, fraction: float) -> float:
    """The first hour at which any quantity of ``aging`` has moved by ``fraction`` (inf: never)."""
    return min(getattr(aging, q).hours_to(fraction) for q in QUANTITIES)


#: three-node conductances that are solid contacts (aged); g_ch, g_ca are gas / stray paths
CONTACT_FIELDS = ("g_cm", "g_mh", "g_ha")


def age_params(params: PlantParams, aging: Aging | None, hours: float) -> PlantParams:
    """Three-node parameters of the module after ``hours`` of operation (unchanged for None)."""
    if aging is None:
        return params
    f = aging.factors(hours)
    return replace(params, **{k: getattr(params, k) * f["contact"] for k in CONTACT_FIELDS},
                   r_ref=params.r_ref * f["r"], alpha_ref=params.alpha_ref * f["alpha"],
                   q_laser=params.q_laser * f["laser"])


def contact_links(net: Network) -> list[int]:
    """Indices of the network's solid-contact links: node-to-node links, and the hot side's links
    to the ambient (:func:`tecctl.plant.defects.hot_side_nodes`)."""
    from tecctl.plant.defects import hot_side_nodes

    hot = hot_side_nodes(net)
    return [k for k, ln in enumerate(net.links) if ln.b is not None or ln.a in hot]


def age_network(net: Network, aging: Aging | None, hours: float) -> Network:
    """A foreign network after ``hours`` of operation (unchanged for None)."""
    if aging is None:
        return net
    f = aging.factors(hours)
    contact = set(contact_links(net))
    links = tuple(replace(ln, g=ln.g * f["contact"]) if k in contact else ln
                  for k, ln in enumerate(net.links))
    return replace(net, links=links, tec=replace(net.tec, r=net.tec.r * f["r"],
                                                 alpha=net.tec.alpha * f["alpha"]),
                   q_laser=net.q_laser * f["laser"])
