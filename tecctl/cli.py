"""The tecctl command line: a thin edge over the library. Heavy imports (torch, pyserial,
python-can, filterpy) happen inside the commands that need them, so ``tecctl --help`` is instant."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import typer
from typer.core import TyperGroup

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


class _OneLineErrors(TyperGroup):
    """The root command: a usage error (an unknown option, a value that does not parse) and a
    :class:`~tecctl.errors.TecctlError` raised while options are parsed (their range checks,
    :func:`tecctl.inputs.option_check`) are one ``error:`` line and their exit code (2), as
    every error inside a command is (:func:`tecctl.commands.common.error_edge`)."""

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             windows_expand_args: bool = True, **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, windows_expand_args,
                                **extra)
        from tecctl.commands.common import err_console
        from tecctl.errors import TecctlError

        try:
            code = super().main(args, prog_name, complete_var, False, windows_expand_args,
                                **extra)
        except typer.TyperException as exc:  # click's usage errors
            if type(exc).__name__ == "NoArgsIsHelpError":  # `tecctl` alone: the help, as typer
                exc.show()  # type: ignore[attr-defined]
            else:
                ctx = getattr(exc, "ctx", None)
                hint = f" (see '{ctx.command_path} -h')" if ctx is not None else ""
                from rich.markup import escape

                err_console.print(f"[bold red]error:[/] {escape(exc.format_message() + hint)}",
                                  highlight=False, soft_wrap=True)
            sys.exit(exc.exit_code)
        except TecctlError as exc:
            err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            err_console.print("aborted", highlight=False)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    name="tecctl",
    cls=_OneLineErrors,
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
