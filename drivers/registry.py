"""The driver registry — now :mod:`tecctl.driver`, re-exported here so that existing imports keep
working."""

from tecctl.driver import (
    BUILTIN_DRIVERS,
    ENTRY_POINT_GROUP,
    available_drivers,
    get_driver_class,
    open_driver,
)

__all__ = ["BUILTIN_DRIVERS", "ENTRY_POINT_GROUP", "available_drivers", "get_driver_class",
           "open_driver"]
