"""Foreign plant families: simulated modules whose structure tecctl's identification does not assume.

Every figure tecctl reported beyond the paper was measured on plants from its own three-node
presets, the same model family that ``tecctl fit`` identifies. These families are written
independently of :mod:`tecctl.plant.threenode` (their own node networks, temperature laws,
integrator and module spread; see :mod:`tecctl.plant.foreign.network`) from the datasheet worked set
of ``plant.md``, so that identification and control can be tested on plants they do not assume.

This module only names the families (it is imported by the CLI's help text and must stay light);
:func:`tecctl.plant.foreign.families.family_network` builds one.
"""

from __future__ import annotations

FAMILY_HELP: dict[str, str] = {
    "junction-ceramic": "foreign: Peltier junction on the cold ceramic, laser node measured, "
                        "gas paths to the lid, T-dependent bond",
    "stray-path": "foreign: strong stray conduction from the hot side to the laser node",
    "four-node": "foreign: laser chip, submount (thermistor), cold ceramic, hot ceramic + sink",
    "lagged-sensor": "foreign: thermistor with a 0.3 s lag and 40 ms ADC dead time",
    "strong-tdep": "foreign: strongly temperature-dependent Seebeck, resistance and conduction",
    "heavy-mount": "foreign: plant.md's heavier package on a slow copper mount",
}

FAMILIES: tuple[str, ...] = tuple(FAMILY_HELP)


def is_foreign(name: object) -> bool:
    """Whether ``name`` is a foreign family (not a three-node preset)."""
    return isinstance(name, str) and name in FAMILY_HELP
