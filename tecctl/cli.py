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
from tecctl.commands import deploy as _deploy
from tecctl.commands import emulate as _emulate
from tecctl.commands import excite as _excite
from tecctl.commands import fit as _fit
from tecctl.commands import info as _info
from tecctl.commands import modules as _modules
from tecctl.commands import ports as _ports
from tecctl.commands import report as _report
from tecctl.commands import tune as _tune

#: one example per command, shown under its options (``--help``)
EXAMPLES = {
    "excite": "tecctl excite --module SN0001 --out runs/SN0001 --lot LOT-A",
    "fit": "tecctl fit runs/SN0001 --out models/SN0001 --budget 3%",
    "accept": "tecctl accept runs/SN0001 --model models/SN0001 --accept paper",
    "control": "tecctl control --module SN0001 -c arxk+pid --scenario step   (the record "
               "finds SN0001's accepted model)",
    "drivers": "tecctl drivers --json",
    "profiles": "tecctl profiles",
    "emulate": "tecctl emulate mecom --tcp 0 --module SN0001 --fault drop@40 --fault nan@2.5s",
    "tune": "tecctl tune --module SN0001 --out gains/SN0001.json",
    "deploy": "tecctl deploy --gains gains/SN0001.json --driver mecom --port /dev/ttyUSB0 "
              "--module SN0001",
    "check": "tecctl check --driver mecom --port /dev/ttyUSB0",
    "ports": "tecctl ports --scan /dev/ttyUSB0",
    "report": "tecctl report SN0001 --out SN0001.html",
    "modules": "tecctl modules show SN0001",
    "list": "tecctl modules list --lot LOT-A",
    "show": "tecctl modules show SN0001 --json",
    "retire": "tecctl modules retire SN0003 --reason scrapped",
    "unretire": "tecctl modules unretire SN0003",
    "correct": "tecctl modules correct run7 SN0007 --reason 'log without a module field'",
    "export": "tecctl modules export --format csv --out line.csv",
}


def terminal_help(text: str | None) -> str | None:
    """A hard-wrapped docstring as the terminal should show it: each paragraph one line, for
    rich to wrap at the terminal's width (typer keeps the source's line breaks and wraps
    again, breaking sentences mid-line). A paragraph starting with ``\b`` keeps its lines."""
    if not text:
        return text
    import inspect

    paragraphs = inspect.cleandoc(text).split("\n\n")
    return "\n\n".join(p.replace("\b\n", "").replace("\b", "") if p.startswith("\b")
                       else " ".join(line.strip() for line in p.splitlines())
                       for p in paragraphs)


def _for_the_terminal(cmd: Any) -> None:
    """Help for people, on every (sub)command: docstrings unwrapped (:func:`terminal_help`),
    an example under the options, and no ``<bool>`` type on a flag nor ``<list[Path]>`` on an
    argument that takes several (its ``LOG...`` says so)."""
    from typer.core import TyperArgument, TyperOption

    cmd.help = terminal_help(cmd.help)
    if cmd.help and not cmd.short_help:  # the command list shows its first sentence
        import re

        first = cmd.help.split("\n\n")[0]
        cmd.short_help = re.split(r"(?<=\.)\s", first, maxsplit=1)[0]
    example = EXAMPLES.get(cmd.name or "")
    if example is not None and not cmd.epilog:
        cmd.epilog = f"Example: {example}"
    for param in getattr(cmd, "params", []):
        if isinstance(param, TyperOption) and param.is_flag and param.metavar is None:
            param.metavar = ""  # shown as the flag's type; nothing else reads a flag's metavar
        elif isinstance(param, TyperOption) and param.multiple and param.metavar is None:
            # a repeatable option: its element's type, "..." for the repeats
            param.metavar = param.display_type(None).replace("<list[", "<").replace("]>", ">...")  # type: ignore[arg-type]
        elif isinstance(param, TyperArgument) and param.nargs != 1:
            param.display_type_rich = lambda ctx: None  # type: ignore[method-assign]
    shown_help = cmd.get_help_option

    def help_option(ctx: Any) -> Any:  # -h/--help is made per context, not in cmd.params
        opt = shown_help(ctx)
        if opt is not None and opt.metavar is None:
            opt.metavar = ""
        return opt

    cmd.get_help_option = help_option
    for sub in getattr(cmd, "commands", {}).values():
        _for_the_terminal(sub)


class _OneLineErrors(TyperGroup):
    """The root command: a usage error (an unknown option, a value that does not parse) and a
    :class:`~tecctl.errors.TecctlError` raised while options are parsed (their range checks,
    :func:`tecctl.inputs.option_check`) are one ``error:`` line and their exit code (2), as
    every error inside a command is (:func:`tecctl.commands.common.error_edge`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _for_the_terminal(self)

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
app.command()(_info.schema)
app.command()(_emulate.emulate)
app.command()(_tune.tune)
app.command()(_deploy.deploy)
app.command()(_check.check)
app.command()(_ports.ports)
app.add_typer(_modules.app)
app.command()(_report.report)


def main() -> None:
    app()
