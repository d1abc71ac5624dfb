"""``tecctl emulate``: a virtual TEC board around the simulated plant, in real time."""

from __future__ import annotations

import threading
import time
from typing import Annotated, Any

import typer

from tecctl.commands.common import (
    SEED,
    AddressOpt,
    ChannelOpt,
    InterfaceOpt,
    ModuleOpt,
    PresetOpt,
    Terminated,
    err_console,
    error_edge,
)
from tecctl.errors import ConfigError
from tecctl.inputs import option_check

BOARDS = ("mecom", "ascii", "can")
DEFAULT_TCP = {"mecom": 50000, "ascii": 50001}


def emulate(
    board: Annotated[str, typer.Argument(help="Board to emulate: mecom, ascii or can.")],
    tcp: Annotated[int | None, typer.Option(
        "--tcp", callback=option_check("--tcp", ge=0, le=65535),
        help="Serve on this loopback TCP port (0 picks a free one). Default: 50000 for "
                      "mecom, 50001 for ascii.")] = None,
    pty: Annotated[bool, typer.Option("--pty", help="Serve on a pseudo-terminal (path printed).")
                   ] = False,
    host: Annotated[str, typer.Option(callback=option_check("--host"),
        help="Address to listen on with --tcp.")] = "127.0.0.1",
    preset: PresetOpt = "paper",
    defect: Annotated[str | None, typer.Option(
        help="Simulator only: a deliberately broken module (weak-sink, sensor-offset, high-r, "
             "weak-bond; tecctl.plant.defects).")] = None,
    module: ModuleOpt = None,
    leads: Annotated[str, typer.Option(
        help="normal, or reversed: the module wired the wrong way round (a positive current "
             "cools it; `tecctl check` must catch it).")] = "normal",
    seed: Annotated[int, typer.Option(callback=SEED,
        help="Sensor-noise seed.")] = 0,
    fault: Annotated[list[str] | None, typer.Option(
        "--fault", callback=option_check("--fault"),
        help="Inject a fault: NAME[@N|@Ts][+] with NAME one of drop, badcrc, garble, "
                        "delay, errorN, nan, range, frozen, disconnect, stuck (CAN). "
                        "Repeatable.")] = None,
    fault_delay: Annotated[float, typer.Option(callback=option_check("--fault-delay", ge=0, le=3600),
        help="Seconds a 'delay' fault holds a reply.")
                           ] = 0.5,
    watchdog: Annotated[float | None, typer.Option(
        callback=option_check("--watchdog", ge=0, le=3600),
        help="Turn the output off after this many seconds without a command (0: never). "
             "Default 1.0 (serial), 0.5 (CAN, as the profile states).")] = None,
    address: AddressOpt = None,
    interface: InterfaceOpt = None,
    channel: ChannelOpt = None,
    duration: Annotated[float | None, typer.Option(callback=option_check("--duration", gt=0, le=1e9),
        help="Stop after this many seconds.")] = None,
) -> None:
    """Run a virtual MeCom, ASCII or CAN board around the simulated plant, in real time.

    MeCom and ASCII serve a loopback TCP port (connect with --port socket://127.0.0.1:PORT) or a
    pseudo-terminal (--port /dev/pts/N); CAN joins a python-can bus (the 'virtual' interface only
    reaches the same process; use socketcan/vcan0 to reach another one).
    """
    with error_edge():
        if board not in BOARDS:
            raise ConfigError(f"unknown board {board!r}; choose one of {', '.join(BOARDS)}")
        if board == "can" and (pty or tcp is not None):
            raise ConfigError("the CAN emulator joins a python-can bus: use --interface/--channel")
        if board != "can" and (interface or channel):
            raise ConfigError(f"--interface/--channel are for the CAN emulator, not {board}")
        if pty and tcp is not None:
            raise ConfigError("choose one of --tcp and --pty")
        stop = threading.Event()
        server = make_emulator(board, tcp=tcp, pty=pty, host=host, preset=preset, module=module, defect=defect,
                               seed=seed, faults=fault or [], fault_delay=fault_delay, leads=leads,
                               watchdog=watchdog, address=address, interface=interface,
                               channel=channel)
        where = server["where"]
        typer.echo(f"{board} emulator ({preset}{', module ' + module if module else ''}"
                   f"{', leads reversed' if leads == 'reversed' else ''}) "
                   f"on {where}", err=True)
        typer.echo(where)  # the one line a script reads: a pyserial URL, a pty path or a bus
        t_end = None if duration is None else time.monotonic() + duration
        try:
            while not stop.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    break
                if not server["alive"]():
                    err_console.print("[yellow]link closed (disconnect fault); stopping[/]")
                    break
                stop.wait(0.05)
        except Terminated:
            raise  # SIGTERM / SIGHUP: its own exit code (143 / 129) from the error edge
        except KeyboardInterrupt:
            pass  # Ctrl-C is how an interactive emulator is meant to stop
        finally:
            shut_down(server)


def shut_down(server: dict[str, Any]) -> None:
    """A clean stop: the emulated output off first (as a board's power-down would), then the
    link closed."""
    try:
        server["plant"].set_output(False)
    finally:
        server["stop"]()


def make_emulator(board: str, *, tcp: int | None = None, pty: bool = False,
                  host: str = "127.0.0.1", preset: str = "paper", module: str | None = None,
                  defect: str | None = None,
                  seed: int = 0, faults: list[str] | None = None, fault_delay: float = 0.5,
                  watchdog: float | None = None, address: int | None = None,
                  interface: str | None = None, channel: str | None = None,
                  clock: Any = None, leads: str = "normal") -> dict[str, Any]:
    """Build and start an emulator; returns ``where`` (URL, path or bus), ``alive``, ``stop``,
    and the ``board`` (the protocol object) and ``plant`` (its :class:`PlantBoard`)."""
    from tecctl_drivers.emulators.board import FaultPlan, PlantBoard

    if watchdog is None:
        watchdog = 0.5 if board == "can" else 1.0
    plant = PlantBoard(preset=preset, module=module, defect=defect, seed=seed, clock=clock,
                       watchdog_s=watchdog, leads=leads)
    if board == "can":
        import can

        from tecctl_drivers.emulators import can_emu

        plan = FaultPlan.parse(faults or [], can_emu.SUPPORTED_FAULTS, fault_delay)
        iface, chan = interface or "virtual", channel or "tecctl"
        try:
            bus = can.Bus(interface=iface, channel=chan)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ConfigError(f"cannot open CAN {iface}:{chan}: {exc}") from None
        node = 1 if address is None else address
        cb = can_emu.CanBoard(bus, plant, node=node, faults=plan).start()

        def stop_can() -> None:
            cb.stop()
            bus.shutdown()

        return {"where": f"can {iface}:{chan} node {node}", "alive": lambda: True,
                "stop": stop_can, "board": cb, "plant": plant}
    from tecctl_drivers.emulators.serve import PtyServer, TcpServer

    proto: Any
    if board == "mecom":
        from tecctl_drivers.emulators import mecom_emu

        plan = FaultPlan.parse(faults or [], mecom_emu.SUPPORTED_FAULTS, fault_delay)
        proto = mecom_emu.MeComBoard(plant, address=address or 0, faults=plan)
    else:
        from tecctl_drivers.emulators import ascii_emu

        if address is not None:
            raise ConfigError("the ASCII board has no address")
        plan = FaultPlan.parse(faults or [], ascii_emu.SUPPORTED_FAULTS, fault_delay)
        proto = ascii_emu.ArroyoBoard(plant, faults=plan)
    server: TcpServer | PtyServer
    if pty:
        server = PtyServer(proto).start()
        where = server.path
    else:
        port = DEFAULT_TCP[board] if tcp is None else tcp
        try:
            server = TcpServer(proto, host=host, port=port).start()
        except OSError as exc:
            raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        where = server.url
    return {"where": where, "alive": server.alive, "stop": server.stop, "board": proto,
            "plant": plant, "server": server}
