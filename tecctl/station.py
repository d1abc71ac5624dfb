"""The station file: a bench's driver, port, limits, profile and spec in one TOML, so a line's
command lines need not repeat them.

Found as ``--station-file PATH`` or, without it, ``tecctl-station.toml`` in the working
directory. It is validated like every input (:class:`tecctl.inputs.documents.StationDoc`:
unknown keys refused, one error line). Its values become the *defaults* of the command's options
(click's ``default_map``), so an option given on the command line, or by its environment
variable, wins; each value still passes the option's own checks. Keys a command has no option
for are not used by it (``profile`` is excite's, ``spec`` accept's). A relative ``profile`` or
``spec`` path is relative to the station file.

::

    # tecctl-station.toml
    station = "line3-bench2"
    driver = "mecom"
    port = "/dev/ttyUSB0"
    baud = 57600
    address = 0
    polarity = "normal"
    profile = "calibration"
    spec = "butterfly"

    [limits]
    current = 1.5          # A: --current-limit
    window = [-5.0, 75.0]  # °C: --tc-min, --tc-max
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import click
import typer

STATION_FILE = "tecctl-station.toml"


def load_station(path: str | Path) -> Any:
    """The validated :class:`~tecctl.inputs.documents.StationDoc` at ``path``."""
    from tecctl.inputs import parse_toml, read_text
    from tecctl.inputs.documents import StationDoc
    from tecctl.inputs.schema import validate

    p = Path(path)
    data = parse_toml(read_text(p, "station file"), f"station file {p}")
    return validate(StationDoc, data, f"station file {p}")


def _relative_to(base: Path, value: str | None) -> str | None:
    """A path-like ``profile`` / ``spec`` relative to the station file; a name as it is."""
    if value is None or not (value.endswith(".toml") or "/" in value):
        return value
    p = Path(value)
    return value if p.is_absolute() else str(base / p)


def option_defaults(doc: Any, base: Path) -> dict[str, Any]:
    """The station's values by the option (parameter) names they set."""
    out: dict[str, Any] = {
        "station": doc.station, "driver": doc.driver, "port": doc.port, "baud": doc.baud,
        "address": doc.address, "polarity": doc.polarity,
        "current_limit": doc.limits.current,
        "profile": _relative_to(base, doc.profile), "spec": _relative_to(base, doc.spec)}
    if doc.limits.window is not None:
        out["tc_min"], out["tc_max"] = doc.limits.window
    return {k: v for k, v in out.items() if v is not None}


def _apply(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """``--station-file``'s callback: processed before every other option (eager), it makes the
    station's values their defaults."""
    path = Path(value) if value is not None else Path(STATION_FILE)
    if value is None and not path.is_file():
        return None
    # a bad file is a ConfigError here: one error line, as any bad option (cli._OneLineErrors)
    defaults = option_defaults(load_station(path), path.parent)
    params = {p.name: p for p in ctx.command.params}
    # an option that may repeat (excite's --port, --address: several modules) takes a list
    ctx.default_map = {**(ctx.default_map or {}),
                       **{k: [v] if getattr(params[k], "multiple", False) else v
                          for k, v in defaults.items() if k in params}}
    return str(path)


StationFileOpt = Annotated[str | None, typer.Option(
    "--station-file", is_eager=True, callback=_apply, envvar="TECCTL_STATION_FILE",
    help=f"Station file (TOML: driver, port, baud, address, polarity, limits, profile, spec); "
         f"default ./{STATION_FILE} if there. Options given here override it.")]
