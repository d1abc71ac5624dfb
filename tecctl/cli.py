"""The tecctl command line: a thin edge over the library. Heavy imports (torch, pyserial,
python-can, filterpy) happen inside the commands that need them, so ``tecctl --help`` is instant."""

from __future__ import annotations

import typer

from tecctl import __version__
from tecctl.commands import accept as _accept
from tecctl.commands import check as _check
from tecctl.commands import control as _control
from tecctl.commands import emulate as _emulate
from tecctl.commands import excite as _excite
from tecctl.commands import fit as _fit
from tecctl.commands import info as _info
from tecctl.commands import modules as _modules
from tecctl.commands import report as _report
from tecctl.commands import tune as _tune

app = typer.Typer(
    name="tecctl",
    help="Hardware-in-the-loop calibration and control of the TEC in a DFB-laser butterfly package.",
    context_settings={"help_option_names": ["-h", "--help"]},
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"tecctl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """Sweep a module (excite), fit its surrogate (fit), and control it (control)."""


app.command()(_excite.excite)
app.command()(_fit.fit)
app.command()(_accept.accept)
app.command()(_control.control)
app.command()(_info.drivers)
app.command()(_info.profiles)
app.command()(_emulate.emulate)
app.command()(_tune.tune)
app.command()(_check.check)
app.add_typer(_modules.app)
app.command()(_report.report)


def main() -> None:
    app()
