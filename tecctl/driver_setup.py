"""Building a driver from its options: the safety limits and the (not yet open) driver that
``excite``, ``tune``, ``control`` and :mod:`tecctl.api` drive."""

from __future__ import annotations

import inspect
import math
from typing import Any

from tecctl.errors import ConfigError

__all__ = ["build_driver", "driver_options", "make_limits"]


def driver_options(cls: type[Any], given: dict[str, Any]) -> dict[str, Any]:
    """Keep the options the user set; refuse ones this driver does not take."""
    accepted = set(inspect.signature(cls.__init__).parameters)
    out: dict[str, Any] = {}
    for key, value in given.items():
        if value is None:
            continue
        if key not in accepted:
            raise ConfigError(f"driver {cls.name!r} does not take --{key.replace('_', '-')}")
        out[key] = value
    return out


def make_limits(current_limit: float, tc_min: float, tc_max: float) -> Any:
    """The safety limits from ``--current-limit/--tc-min/--tc-max``; bad values are a ConfigError."""
    from tecctl.driver import Limits

    if not all(math.isfinite(v) for v in (current_limit, tc_min, tc_max)):
        raise ConfigError(f"invalid safety limits: --current-limit {current_limit:g}, --tc-min "
                          f"{tc_min:g} and --tc-max {tc_max:g} must be finite numbers")
    try:
        return Limits(current_a=current_limit, tc_min_c=tc_min, tc_max_c=tc_max)
    except ValueError as exc:
        raise ConfigError(f"invalid safety limits: {exc}") from None


def build_driver(cls: type[Any], limits: Any, *, preset: str | None, module: str | None,
                 seed: int | None, realtime: bool, polarity: str = "normal", **link: Any) -> Any:
    """The (not yet open) driver of ``--driver``: the simulator's options only when it is the
    simulator, and whichever link options (port, address, baud, interface, channel, timeout)
    the user set; ``--polarity`` when it is not the default (a driver that cannot flip its
    sign refuses it)."""
    from tecctl.driver import POLARITIES

    if polarity not in POLARITIES:
        raise ConfigError(f"--polarity {polarity!r}: choose one of {', '.join(POLARITIES)}")
    sim = ({"preset": preset, "module": module, "seed": seed, "realtime": realtime}
           if cls.simulated else {})
    wiring = {"polarity": polarity} if polarity != "normal" else {}
    return cls(limits=limits, **driver_options(cls, {**sim, **link, **wiring}))
