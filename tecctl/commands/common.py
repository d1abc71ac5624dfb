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

import inspect
import json
import math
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
from tecctl.errors import ConfigError, TecctlError
from tecctl.inputs import SEED_MAX, option_check
from tecctl.jsonable import json_default
from tecctl.plant.foreign import FAMILIES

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
    """While inside: SIGINT raises :class:`KeyboardInterrupt`, SIGTERM / SIGHUP raise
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
            raise KeyboardInterrupt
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


def _strict(o: Any) -> Any:
    """NaN and infinities become null: strict JSON has no literal for them (n/a metrics)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _strict(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_strict(v) for v in o]
    return o


def print_json(data: Any) -> None:
    text = json.dumps(_strict(json.loads(json.dumps(data, default=json_default))), indent=2,
                      allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def lazy(module: str, attr: str) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        import importlib

        return getattr(importlib.import_module(module), attr)(*args, **kwargs)

    return call
