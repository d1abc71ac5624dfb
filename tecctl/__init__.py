"""tecctl: hardware-in-the-loop calibration and control of a DFB laser's TEC."""

__version__ = "0.1.0"
