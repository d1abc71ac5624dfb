"""tecctl: hardware-in-the-loop calibration and control of a DFB laser's TEC.

The Python API is :mod:`tecctl.api` (sweep, fit, tune, control, the calibration record); it is
imported on first use (``tecctl.api``), so ``import tecctl`` stays instant."""

from typing import Any

__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name == "api":
        import importlib

        return importlib.import_module("tecctl.api")
    raise AttributeError(f"module 'tecctl' has no attribute {name!r}")
