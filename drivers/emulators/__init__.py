"""Virtual TEC driver boards around the simulated plant, for users without hardware and for tests.

Each emulator speaks its protocol with its **own** parsing and formatting code (nothing is shared
with the drivers' encoders except the plant), so a driver bug cannot hide behind the same bug in
the emulator:

- :mod:`.mecom_emu` — a Meerstetter MeCom board (follows ``mecom.md`` to the character);
- :mod:`.ascii_emu` — an Arroyo-style line-protocol TEC source;
- :mod:`.can_emu` — a board speaking tecctl's CAN profile (``tec_can.dbc``) on a python-can bus.

:mod:`.board` holds what they share: the plant on an injected clock, the output stage, the
watchdog and the fault plan; :mod:`.serve` carries the byte protocols over loopback TCP or a
pseudo-terminal.
"""

from tecctl_drivers.emulators.board import FAULT_NAMES, Fault, FaultPlan, PlantBoard, parse_fault

__all__ = ["FAULT_NAMES", "Fault", "FaultPlan", "PlantBoard", "parse_fault"]
