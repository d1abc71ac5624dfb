"""``tecctl drivers``, ``tecctl profiles`` and ``tecctl schema``."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from tecctl.commands.common import JsonOpt, out_console, print_json


def drivers(json_out: JsonOpt = False) -> None:
    """List the registered drivers (built-in and from the `tecctl.drivers` entry points)."""
    from tecctl.driver import available_drivers

    d = available_drivers()
    if json_out:
        print_json({"drivers": {k: {"target": v[0], "description": v[1]}
                                for k, v in d.items()}}, command="drivers")
        return
    t = Table()
    for c in ("driver", "description", "implemented by"):  # folded, never cut at 80 columns
        t.add_column(c, overflow="fold")
    for name, (target, desc) in d.items():
        t.add_row(name, desc, target)
    out_console.print(t)


def profiles(json_out: JsonOpt = False) -> None:
    """List the built-in excitation profiles (copy one and pass its path to --profile)."""
    from tecctl.profiles import list_profiles

    rows = list_profiles()
    if json_out:
        print_json({"profiles": dict(rows)}, command="profiles")
        return
    t = Table()
    for c in ("profile", "description"):
        t.add_column(c, overflow="fold")
    for name, desc in rows:
        t.add_row(name, desc)
    out_console.print(t)


def schema(
    command: Annotated[str | None, typer.Argument(
        help="One command's output (e.g. fit, 'modules list'); default every command's.",
        metavar="[COMMAND]")] = None,
) -> None:
    """Print the JSON Schema (draft 2020-12) of every command's --json output: schema
    tecctl/1, one object per command with `schema` and `command` first.

    Example: tecctl schema fit > fit.schema.json
    """
    import json
    import sys

    from tecctl.commands.common import error_edge
    from tecctl.outputs import json_schema

    with error_edge():
        sys.stdout.write(json.dumps(json_schema(command), indent=2) + "\n")
