"""``tecctl drivers`` and ``tecctl profiles``."""

from __future__ import annotations

from rich.table import Table

from tecctl.commands.common import JsonOpt, out_console, print_json


def drivers(json_out: JsonOpt = False) -> None:
    """List the registered drivers (built-in and from the `tecctl.drivers` entry points)."""
    from tecctl.driver import available_drivers

    d = available_drivers()
    if json_out:
        print_json({k: {"target": v[0], "description": v[1]} for k, v in d.items()})
        return
    t = Table("driver", "description", "implemented by")
    for name, (target, desc) in d.items():
        t.add_row(name, desc, target)
    out_console.print(t)


def profiles(json_out: JsonOpt = False) -> None:
    """List the built-in excitation profiles (copy one and pass its path to --profile)."""
    from tecctl.profiles import list_profiles

    rows = list_profiles()
    if json_out:
        print_json(dict(rows))
        return
    t = Table("profile", "description")
    for name, desc in rows:
        t.add_row(name, desc)
    out_console.print(t)
