"""The abstract TEC driver — now :mod:`tecctl.driver`, re-exported here so that existing imports
and third-party drivers written against ``tecctl_drivers.base`` keep working."""

from tecctl.driver import Driver, Limits, Sample

__all__ = ["Driver", "Limits", "Sample"]
