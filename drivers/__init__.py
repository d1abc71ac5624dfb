"""tecctl's driver layer: one small abstract base, a lazy registry, and the built-in drivers.

Installed as the ``tecctl_drivers`` package (the folder is ``drivers/`` in the source tree).
"""

from tecctl_drivers.base import Driver, Limits, Sample
from tecctl_drivers.registry import available_drivers, get_driver_class, open_driver

__all__ = ["Driver", "Limits", "Sample", "available_drivers", "get_driver_class", "open_driver"]
