"""tecctl's built-in drivers: implementations of the :mod:`tecctl.driver` contract.

Installed as the ``tecctl_drivers`` package (the folder is ``drivers/`` in the source tree). The
contract and the registry live in tecctl; they are re-exported here for existing imports.
"""

from tecctl.driver import Driver, Limits, Sample, available_drivers, get_driver_class, open_driver

__all__ = ["Driver", "Limits", "Sample", "available_drivers", "get_driver_class", "open_driver"]
