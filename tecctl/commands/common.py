"""What every command shares: consoles, the error edge, and driver options.

Exit codes (the error edge, :func:`error_edge`): 0 success; 1 a run that failed; 2 bad input (a
:class:`~tecctl.errors.ConfigError`, a bad log, the record); 3 a driver or board fault; 4 a safety
limit tripped (window, runaway); 9 a board failed its commissioning check; 130 interrupted (Ctrl-C, SIGINT); 143 terminated (SIGTERM); 129 hung up (SIGHUP).
Every one of them leaves the TEC output disabled: SIGTERM and SIGHUP are raised in the main
thread as :class:`Terminated`, a :class:`KeyboardInterrupt`, so they unwind through exactly the
code Ctrl-C does (the driver's ``__exit__`` turns the output off, the log is closed with the
reason). A second signal while that cleanup runs is noted, not raised, so it cannot cut it short.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Annotated, Any

import typer
from rich.console import Console

from tecctl.driver import DEFAULT_TC_MAX_C, DEFAULT_TC_MIN_C
from tecctl.driver_setup import build_driver, driver_options, make_limits
from tecctl.errors import ConfigError, TecctlError
from tecctl.inputs import SEED_MAX, option_check
from tecctl.jsonable import json_default
from tecctl.plant.foreign import FAMILIES

__all__ = ["build_driver", "driver_options", "make_limits"]  # the commands import them from here

err_console = Console(stderr=True)
out_console = Console()

DriverOpt = Annotated[str, typer.Option("--driver", "-d", help="Driver name (see `tecctl drivers`).",
                                        envvar="TECCTL_DRIVER")]
PresetOpt = Annotated[str, typer.Option(help="Simulated plant preset: paper, butterfly (three-node) "
                                        f"or a foreign family: {', '.join(FAMILIES)}.",
                                        envvar="TECCTL_PRESET")]


def _serial_option(value: str | None) -> str | None:
    """``--module``: a serial is an identifier, never a path (:mod:`tecctl.serials`)."""
    from tecctl.serials import serial_problem

    if value is not None and (why := serial_problem(value)) is not None:
        err_console.print(f"[bold red]error:[/] --module: {why}", highlight=False, soft_wrap=True)
        raise typer.Exit(2)
    return value


ModuleOpt = Annotated[str | None, typer.Option(
    "--module", "-m", help="Module serial number (A-Z a-z 0-9 . _ -, up to 64); on sim it seeds "
                           "a reproducible ±10 % spread.", callback=_serial_option)]
def _serial_list_option(value: str | None) -> list[str] | None:
    """``--module SN1,SN2,...``: one serial, or several (one module per address or port)."""
    if value is None:
        return None
    serials = value.split(",")
    for sn in serials:
        _serial_option(sn)
    if len(set(serials)) != len(serials):
        err_console.print(f"[bold red]error:[/] --module {value}: a serial appears twice",
                          highlight=False, soft_wrap=True)
        raise typer.Exit(2)
    return serials


def parse_addresses(text: str, name: str = "--address") -> list[int]:
    """``1`` or ``1,2,3`` (0..255 each, no repeats): the addresses of modules on one bus."""
    out = []
    for part in text.split(","):
        try:
            out.append(int(part.strip()))
        except ValueError:
            raise ConfigError(f"{name} {text!r}: addresses are integers 0..255, "
                              "comma-separated") from None
    bad = [a for a in out if not 0 <= a <= 255]
    if bad:
        raise ConfigError(f"{name}: must be within [0, 255], got {bad[0]}")
    if len(set(out)) != len(out):
        raise ConfigError(f"{name} {text}: an address appears twice")
    return out


def _address_list_option(value: str | None) -> list[int] | None:
    return None if value is None else parse_addresses(value)


ModuleListOpt = Annotated[str | None, typer.Option(
    "--module", "-m", help="Module serial number (A-Z a-z 0-9 . _ -, up to 64); several, "
                           "comma-separated, for several modules at once (one per address or "
                           "port); on sim it seeds a reproducible ±10 % spread.",
    callback=_serial_list_option)]
AddressListOpt = Annotated[str | None, typer.Option(
    "--address", help="Device address (MeCom, 0..255) or node id (CAN); several, "
                      "comma-separated (1,2,3), for modules sharing one bus.",
    callback=_address_list_option)]
PortOpt = Annotated[str | None, typer.Option(
    help="Serial port or pyserial URL (/dev/ttyUSB0, socket://host:port, loop://).",
    envvar="TECCTL_PORT", callback=option_check("--port"))]
AddressOpt = Annotated[int | None, typer.Option(
    help="Device address (MeCom, 0..255) or node id (CAN).", callback=option_check(
        "--address", ge=0, le=255))]
BaudOpt = Annotated[int | None, typer.Option(
    help="Serial baud rate (driver default if unset).",
    callback=option_check("--baud", ge=50, le=10_000_000))]
InterfaceOpt = Annotated[str | None, typer.Option(
    help="python-can interface (socketcan, pcan, virtual, …).",
    callback=option_check("--interface"))]
ChannelOpt = Annotated[str | None, typer.Option(
    help="python-can channel (can0, PCAN_USBBUS1, …).", callback=option_check("--channel"))]
TimeoutOpt = Annotated[float | None, typer.Option(
    help="Per-request timeout in seconds.", callback=option_check("--timeout", gt=0, le=3600))]
RealtimeOpt = Annotated[bool, typer.Option(help="Run the simulator in wall-clock time.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print a machine-readable summary on stdout.")]
CurrentLimitOpt = Annotated[float, typer.Option(help="Current clamp (A).")]
TcMinOpt = Annotated[float, typer.Option(help="Lower edge of the Tc safety window (°C).")]
TcMaxOpt = Annotated[float, typer.Option(
    help="Upper edge of the Tc safety window (°C); default 75, a DFB laser's rated case "
         "temperature.")]
#: the default window's edges (°C): :class:`tecctl.driver.Limits`'s
TC_MIN_DEFAULT = DEFAULT_TC_MIN_C
TC_MAX_DEFAULT = DEFAULT_TC_MAX_C
PolarityOpt = Annotated[str, typer.Option(
    help="normal, or reversed: the module's leads are wired the wrong way round (a positive "
         "board current cools); tecctl then flips every command and current readback at the "
         "driver, so controllers and logs keep its sign (+ heats).", envvar="TECCTL_POLARITY")]
NoCheckOpt = Annotated[bool, typer.Option(
    "--no-check", help="On a board: skip the commissioning check (sensor, current readback, "
                       "polarity pulse) that runs before anything drives the module.")]
DbOpt = Annotated[str | None, typer.Option(
    "--db", help="Calibration record (SQLite); default ./tecctl.db.", envvar="TECCTL_DB")]
StationOpt = Annotated[str | None, typer.Option(
    help="Station name recorded with the run; default the host name.", envvar="TECCTL_STATION",
    callback=option_check("--station"))]
LotOpt = Annotated[str | None, typer.Option(help="Production lot recorded with the run.",
                                            callback=option_check("--lot"))]
SEED = option_check("--seed", ge=0, le=SEED_MAX)  # numpy refuses a negative seed


INTERRUPT_EXIT = 130  # 128 + SIGINT
SIGNAL_EXITS = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}  # 128 + signal


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT), raised by :func:`stop_signals`: a subclass, not ``KeyboardInterrupt``
    itself, because CPython marks the process to end by re-raising SIGINT (exit -2, not 130)
    whenever a bare ``KeyboardInterrupt`` leaves code run by ``exec``/``eval`` of a string
    (``dataclasses``, ``namedtuple`` and scipy's lazy imports all do that), even when an outer
    frame catches it. It checks the exception's exact type, so a subclass is never marked."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised like Ctrl-C so every cleanup path for it runs."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def reason(self) -> str:
        return f"terminated ({signal.Signals(self.signum).name})"

    @property
    def exit_code(self) -> int:
        return SIGNAL_EXITS.get(signal.Signals(self.signum), 128 + self.signum)


def stop_reason(exc: BaseException) -> str:
    """What a log's ``end_reason`` says for an interrupt: Ctrl-C or the signal's name."""
    return exc.reason if isinstance(exc, Terminated) else "interrupted (Ctrl-C)"


@contextmanager
def stop_signals() -> Iterator[None]:
    """While inside: SIGINT raises :class:`Interrupted` (a ``KeyboardInterrupt``), SIGTERM / SIGHUP raise
    :class:`Terminated` — once; a later one (during the cleanup the first started) is only
    reported. Previous handlers come back on exit, unless a signal fired: then the three stay
    ignored, so nothing after the cleanup can change how the process ends. Outside the main
    thread (where Python delivers signals) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        if fired:
            err_console.print(f"[yellow]{signal.Signals(signum).name} again: already stopping, "
                              "disabling the output[/]")
            return
        fired.append(signum)
        if signum == signal.SIGINT:
            raise Interrupted
        raise Terminated(signum)

    saved = {sig: signal.signal(sig, handler) for sig in SIGNAL_EXITS}
    try:
        yield
    finally:
        for sig, old in saved.items():
            if fired:
                # the process is on its way out with the first signal's exit code: a later one
                # must not end it another way (the restored Ctrl-C handler raising in click's
                # exit path, or the default action once the interpreter resets its Python
                # handlers at shutdown, which made a double Ctrl-C exit -2). SIG_IGN survives
                # that reset.
                signal.signal(sig, signal.SIG_IGN)
            else:
                signal.signal(sig, signal.SIG_DFL if old is None else old)  # None: set outside


@contextmanager
def error_edge() -> Iterator[None]:
    """Turn domain errors into one line on stderr and a non-zero exit (never a traceback);
    Ctrl-C, SIGTERM and SIGHUP into their exit codes (see the module docstring)."""
    try:
        with stop_signals():
            yield
    except TecctlError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(exc.exit_code) from None
    except Terminated as exc:
        err_console.print(f"[bold yellow]{exc.reason}[/]: output disabled")
        raise typer.Exit(exc.exit_code) from None
    except KeyboardInterrupt:
        err_console.print("[bold yellow]interrupted[/]: output disabled")
        raise typer.Exit(INTERRUPT_EXIT) from None


@contextmanager
def step_bars(show: bool) -> Iterator[Callable[..., None] | None]:
    """A library call's ``progress(step, fraction)`` as transient rich rows on stderr, one per
    step (a new step completes the ones before: they run one after the other); an optional
    third argument relabels the step's row (e.g. with the best cost so far). ``show``: the
    caller's ``not json_out and err_console.is_terminal``; off, it yields None (nothing drawn,
    nothing for the library to call)."""
    if not show:
        yield None
        return
    from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                  console=err_console, transient=True) as bar:
        rows: dict[str, TaskID] = {}

        def step(name: str, fraction: float, label: str | None = None) -> None:
            if name not in rows:
                for earlier in rows.values():
                    bar.update(earlier, completed=1.0)
                rows[name] = bar.add_task(name, total=1.0)
            bar.update(rows[name], completed=fraction, description=label or name)

        yield step


def print_json(data: dict[str, Any], command: str) -> None:
    """Print ``data`` as the versioned ``--json`` object of ``command``:
    :func:`tecctl.outputs.envelope` around it, every float rounded (:mod:`tecctl.outputs`);
    ``TECCTL_STRICT_JSON=1`` checks it against its schema first."""
    from tecctl.outputs import envelope, rounded

    plain = json.loads(json.dumps(data, default=json_default))
    obj = rounded(envelope(command, plain))  # rounded also makes NaN / inf null
    if os.environ.get("TECCTL_STRICT_JSON") == "1":
        from tecctl.outputs import check

        check(obj)  # a mismatch is a bug here: its traceback is wanted
    text = json.dumps(obj, indent=2, allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def lazy(module: str, attr: str) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        import importlib

        return getattr(importlib.import_module(module), attr)(*args, **kwargs)

    return call
