"""The one interface the ``sim`` driver and the board emulators run a simulated module through.

Any plant family satisfies :class:`ModulePlant`: tecctl's own three-node model (through
:class:`tecctl.plant.factory.ThreeNodeModule`) and the foreign families of
:mod:`tecctl.plant.foreign`, whose structure the identification does not assume. Temperatures are
°C, currents A (positive heats the laser), times s.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class ModulePlant(Protocol):
    """A simulated module stepped at a fixed integration period.

    ``q_laser`` (W) and ``t_amb`` (°C) are settable disturbances (a bias-current step, an ambient
    change) that act from the next step on.
    """

    dt: float
    q_laser: float
    t_amb: float
    #: sensor noise (K, 1 sigma) the driver adds to :meth:`measured_tc`
    noise_k: float

    def reset(self, tc: float) -> None:
        """Put the module at rest with its measured node at ``tc``; the other nodes take the
        values of a steady state around that pinned node with no current."""
        ...

    def step(self, current: float, duration: float | None = None) -> Any:
        """Advance ``duration`` s (one period if None; rounded to whole periods, at least one)
        with ``current`` held (zero-order hold)."""
        ...

    def measured_tc(self) -> float:
        """What the temperature sensor reads now, before noise (°C): for a lagged, delayed
        thermistor the lagged, delayed value, not the node's."""
        ...

    def truth(self, current: float) -> dict[str, float]:
        """The true state for scoring: ``tc`` (the true temperature of the node the sensor sits
        on, before its lag, delay and noise: what the loop is asked to hold), ``tm`` and ``th``
        (the nearest analogues of the three-node model's middle and hot nodes), ``q_load`` (W),
        ``dtc_dt`` (K/s, ``tc``'s derivative under ``current``) and, where the laser chip is a
        node of its own, ``laser`` (°C)."""
        ...

    def settle(self, tc: float) -> float:
        """Put the module in the steady state that holds the *measured* node at ``tc`` and return
        that holding current (A). Raises ValueError/RuntimeError where no current holds it."""
        ...

    def terminal_voltage(self, current: float) -> float:
        """The module's terminal voltage (V) under ``current``: I·R plus the Seebeck EMF."""
        ...

    def describe(self) -> dict[str, Any]:
        """The plant's parameters as JSON-able values (recorded in a log's meta)."""
        ...

    def snapshot(self) -> Any:
        """An opaque copy of everything :meth:`step` evolves and reads (the state, a sensor's lag
        and delay line, the time, ``q_laser`` and ``t_amb``), so a search over input sequences
        (:mod:`tecctl.control.bounds_sim`) can branch from one point without re-simulating the
        common prefix. Later steps never change a snapshot."""
        ...

    def restore(self, snapshot: Any) -> None:
        """Return to the point :meth:`snapshot` took (the snapshot stays usable)."""
        ...
