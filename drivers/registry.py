"""Driver registry: name -> "module:Class", imported only when asked for (so ``tecctl --help``
never imports pyserial or python-can), extended by third parties through the entry-point group
``tecctl.drivers``::

    [project.entry-points."tecctl.drivers"]
    myboard = "my_package.board:MyBoardDriver"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from tecctl.errors import DriverNotAvailable

ENTRY_POINT_GROUP = "tecctl.drivers"

BUILTIN_DRIVERS: dict[str, tuple[str, str]] = {
    "sim": ("tecctl_drivers.sim:SimDriver", "simulated three-node TEC plant (default)"),
    "mecom": ("tecctl_drivers.mecom:MeComDriver", "Meerstetter TEC boards over MeCom serial/TCP"),
    "ascii": ("tecctl_drivers.ascii:AsciiDriver", "Arroyo-style SCPI TEC sources (line-based serial)"),
    "can": ("tecctl_drivers.can_driver:CanDriver", "tecctl CAN TEC profile over python-can"),
}


def available_drivers() -> dict[str, tuple[str, str]]:
    """Every known driver: name -> (target, description). Built-ins first, then entry points
    (an entry point may not shadow a built-in)."""
    out = dict(BUILTIN_DRIVERS)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in out:
            out[ep.name] = (ep.value, f"third-party driver from {ep.value.split(':')[0]}")
    return out


def get_driver_class(name: str) -> type[Any]:
    drivers = available_drivers()
    if name not in drivers:
        raise DriverNotAvailable(f"unknown driver {name!r}; available: {', '.join(sorted(drivers))}")
    target = drivers[name][0]
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DriverNotAvailable(f"driver {name!r} cannot be loaded: {exc}") from exc
    try:
        cls: type[Any] = getattr(module, cls_name)
        return cls
    except AttributeError:
        raise DriverNotAvailable(f"driver {name!r}: {module_name} has no {cls_name}") from None


def open_driver(name: str, **options: Any) -> Any:
    """Instantiate (not yet open) the driver ``name`` with its options."""
    cls = get_driver_class(name)
    try:
        return cls(**options)
    except TypeError as exc:
        raise DriverNotAvailable(f"driver {name!r} does not take these options: {exc}") from exc
