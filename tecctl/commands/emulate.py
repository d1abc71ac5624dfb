"""``tecctl emulate``: a virtual TEC board around the simulated plant, in real time."""

from __future__ import annotations

import threading
import time
from typing import Annotated, Any, cast

import typer

from tecctl.commands.common import (
    SEED,
    AddressListOpt,
    ChannelOpt,
    InterfaceOpt,
    ModuleListOpt,
    PresetOpt,
    Terminated,
    err_console,
    error_edge,
)
from tecctl.errors import ConfigError
from tecctl.inputs import option_check

BOARDS = ("mecom", "ascii", "can")
DEFAULT_TCP = {"mecom": 50000, "ascii": 50001}
#: the line speed a serial board's replies are paced at unless ``--baud`` says otherwise: the
#: boards' factory defaults (MeCom 57600, Arroyo 38400)
DEFAULT_BAUD = {"mecom": 57600, "ascii": 38400}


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
    module: ModuleListOpt = None,
    leads: Annotated[str, typer.Option(
        help="normal, or reversed: the module wired the wrong way round (a positive current "
             "cools it; `tecctl check` must catch it).")] = "normal",
    seed: Annotated[int, typer.Option(callback=SEED,
        help="Sensor-noise seed.")] = 0,
    # the help is rich markup: "\\[" is a literal bracket ("[@N…]" would be a tag)
    fault: Annotated[list[str] | None, typer.Option(
        "--fault", callback=option_check("--fault"),
        help="Inject a fault: NAME\\[@N|@Ts]\\[+] with NAME one of drop, badcrc, garble, "
                        "delay, errorN, nan, range, frozen, disconnect, stuck (CAN); NAME@N "
                        "fires once at the N-th request the board receives (default 50), "
                        "NAME@Ts once at the first request T seconds after the first one, a "
                        "trailing + at that request and every one after it (drop@40+). "
                        "Repeatable.")] = None,
    fault_delay: Annotated[float, typer.Option(callback=option_check("--fault-delay", ge=0, le=3600),
        help="Seconds a 'delay' fault holds a reply.")
                           ] = 0.5,
    watchdog: Annotated[float | None, typer.Option(
        callback=option_check("--watchdog", ge=0, le=3600),
        help="Turn the output off after this many seconds without a command (0: never). "
             "Default 1.0 (serial), 0.5 (CAN, as the profile states).")] = None,
    address: AddressListOpt = None,
    interface: InterfaceOpt = None,
    channel: ChannelOpt = None,
    duration: Annotated[float | None, typer.Option(callback=option_check("--duration", gt=0, le=1e9),
        help="Stop after this many seconds.")] = None,
    baud: Annotated[int | None, typer.Option(
        callback=option_check("--baud", ge=0, le=10_000_000),
        help="Pace replies as a serial line of this speed would (8N1, 10 bits a byte, request "
             "and reply), plus --latency-ms; 0: bytes travel instantly. Default the board's "
             "(mecom 57600, ascii 38400).")] = None,
    latency_ms: Annotated[float, typer.Option(
        "--latency-ms", callback=option_check("--latency-ms", ge=0, le=10_000),
        help="The board's response latency per reply (ms), with a line speed.")] = 1.0,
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
        if board == "can" and baud is not None:
            raise ConfigError("--baud is for the serial emulators (mecom, ascii), not can")
        line_baud = DEFAULT_BAUD.get(board) if baud is None else (baud or None)
        # one address and one module: one board, as before; lists: a line of boards (mecom)
        # the list options' callbacks made lists of them
        addresses = cast("list[int] | None", address)
        modules = cast("list[str] | None", module)
        one_board = len(addresses or [0]) == 1 and len(modules or [""]) == 1
        addr: int | list[int] | None = (addresses[0] if addresses else None) if one_board \
            else addresses
        mod: str | list[str] | None = (modules[0] if modules else None) if one_board else modules
        stop = threading.Event()
        server = make_emulator(board, tcp=tcp, pty=pty, host=host, preset=preset, module=mod,
                               defect=defect, seed=seed, faults=fault or [],
                               fault_delay=fault_delay, leads=leads,
                               watchdog=watchdog, address=addr, interface=interface,
                               channel=channel, baud=line_baud, latency_s=latency_ms / 1e3)
        where = server["where"]
        boards = (f", {len(server['plants'])} boards at addresses "
                  f"{','.join(map(str, addresses or []))}" if not one_board else "")
        typer.echo(f"{board} emulator ({preset}{', module ' + ','.join(modules) if modules else ''}"
                   f"{boards}"
                   f"{', leads reversed' if leads == 'reversed' else ''}"
                   f"{f', {line_baud} baud + {latency_ms:g} ms' if line_baud else ''}) "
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
        for plant in server.get("plants", [server["plant"]]):
            plant.set_output(False)
    finally:
        server["stop"]()


def make_emulator(board: str, *, tcp: int | None = None, pty: bool = False,
                  host: str = "127.0.0.1", preset: str = "paper",
                  module: str | list[str] | None = None, defect: str | None = None,
                  seed: int = 0, faults: list[str] | None = None, fault_delay: float = 0.5,
                  watchdog: float | None = None, address: int | list[int] | None = None,
                  interface: str | None = None, channel: str | None = None,
                  clock: Any = None, leads: str = "normal", baud: int | None = None,
                  latency_s: float | None = None) -> dict[str, Any]:
    """Build and start an emulator; returns ``where`` (URL, path or bus), ``alive``, ``stop``,
    and the ``board`` (the protocol object) and ``plant`` (its :class:`PlantBoard`).

    ``baud`` paces a serial board's replies as that line would (None: instant, the tests'
    default); ``latency_s`` is the board's response latency on top (default
    :data:`tecctl_drivers.emulators.serve.BOARD_LATENCY_S`). ``address`` and ``module`` as
    lists (mecom): several boards on one line, one per address, the i-th module behind the
    i-th address (``plants``: every board's; ``plant`` the first's)."""
    from tecctl_drivers.emulators.board import FaultPlan, PlantBoard

    if watchdog is None:
        watchdog = 0.5 if board == "can" else 1.0
    addresses = address if isinstance(address, list) else None
    modules = module if isinstance(module, list) else None
    if addresses is not None or modules is not None:
        if board != "mecom":
            raise ConfigError(f"several modules on one line need an addressed bus (mecom), "
                              f"not {board}")
        return _mecom_line(addresses or list(range(1, len(modules or []) + 1)), modules,
                           pty=pty, tcp=tcp, host=host, preset=preset, defect=defect, seed=seed,
                           faults=faults or [], fault_delay=fault_delay, watchdog=watchdog,
                           clock=clock, leads=leads, baud=baud, latency_s=latency_s)
    assert not isinstance(module, list) and not isinstance(address, list)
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
    from tecctl_drivers.emulators.serve import BOARD_LATENCY_S, PtyServer, TcpServer

    latency = BOARD_LATENCY_S if latency_s is None else latency_s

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
        server = PtyServer(proto, baud=baud, latency_s=latency).start()
        where = server.path
    else:
        port = DEFAULT_TCP[board] if tcp is None else tcp
        try:
            server = TcpServer(proto, host=host, port=port, baud=baud,
                               latency_s=latency).start()
        except OSError as exc:
            raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        where = server.url
    return {"where": where, "alive": server.alive, "stop": server.stop, "board": proto,
            "plant": plant, "plants": [plant], "server": server}


def _mecom_line(addresses: list[int], modules: list[str] | None, *, pty: bool, tcp: int | None,
                host: str, preset: str, defect: str | None, seed: int, faults: list[str],
                fault_delay: float, watchdog: float, clock: Any, leads: str, baud: int | None,
                latency_s: float | None) -> dict[str, Any]:
    """Several MeCom boards on one line (:class:`~tecctl_drivers.emulators.mecom_emu.MeComLine`):
    the i-th address holds the i-th module, each its own plant (the fault plan is each board's:
    it counts the requests addressed to that board)."""
    from tecctl_drivers.emulators import mecom_emu
    from tecctl_drivers.emulators.board import FaultPlan, PlantBoard
    from tecctl_drivers.emulators.serve import BOARD_LATENCY_S, PtyServer, TcpServer

    if modules is not None and len(modules) != len(addresses):
        raise ConfigError(f"{len(modules)} modules for {len(addresses)} addresses: give one "
                          "module per address")
    if len(set(addresses)) != len(addresses) or 255 in addresses:
        raise ConfigError(f"--address {','.join(map(str, addresses))}: each board needs its own "
                          "address (0-254; 255 is broadcast)")
    plants, boards = [], []
    for k, addr in enumerate(addresses):
        plant = PlantBoard(preset=preset, module=None if modules is None else modules[k],
                           defect=defect, seed=seed + k, clock=clock, watchdog_s=watchdog,
                           leads=leads)
        plan = FaultPlan.parse(faults, mecom_emu.SUPPORTED_FAULTS, fault_delay)
        plants.append(plant)
        boards.append(mecom_emu.MeComBoard(plant, address=addr, faults=plan))
    line = mecom_emu.MeComLine(boards)
    latency = BOARD_LATENCY_S if latency_s is None else latency_s
    server: TcpServer | PtyServer
    if pty:
        server = PtyServer(line, baud=baud, latency_s=latency).start()
        where = server.path
    else:
        port = DEFAULT_TCP["mecom"] if tcp is None else tcp
        try:
            server = TcpServer(line, host=host, port=port, baud=baud, latency_s=latency).start()
        except OSError as exc:
            raise ConfigError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        where = server.url

    return {"where": where, "alive": server.alive, "stop": server.stop, "board": line,
            "plant": plants[0], "plants": plants, "server": server}
