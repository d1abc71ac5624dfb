"""``tecctl excite``: drive an excitation profile and log the cold-side response."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, cast

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from tecctl.commands.common import (
    SEED,
    TC_MAX_DEFAULT,
    BaudOpt,
    ChannelOpt,
    CurrentLimitOpt,
    DbOpt,
    DriverOpt,
    InterfaceOpt,
    JsonOpt,
    LotOpt,
    ModuleListOpt,
    NoCheckOpt,
    PolarityOpt,
    PresetOpt,
    RealtimeOpt,
    StationOpt,
    TcMaxOpt,
    TcMinOpt,
    TimeoutOpt,
    err_console,
    error_edge,
    out_console,
    parse_addresses,
    print_json,
)
from tecctl.errors import ConfigError
from tecctl.inputs import option_check
from tecctl.station import StationFileOpt


def excite(
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Log directory to write.")
                   ] = None,
    profile: Annotated[str, typer.Option("--profile", "-p",
                                         help="Profile name (see `tecctl profiles`) or TOML path.")
                       ] = "calibration",
    driver: DriverOpt = "sim",
    module: ModuleListOpt = None,
    preset: PresetOpt = "paper",
    defect: Annotated[str | None, typer.Option(
        help="Simulator only: a deliberately broken module (weak-sink, sensor-offset, high-r, "
             "weak-bond; tecctl.plant.defects).")] = None,
    duration: Annotated[float | None, typer.Option(callback=option_check("--duration", gt=0, le=1e9),
        help="Cap the total duration (s).")] = None,
    seed: Annotated[int | None, typer.Option(callback=SEED,
        help="Override the profile's seed.")] = None,
    realtime: RealtimeOpt = False,
    port: Annotated[list[str] | None, typer.Option(
        "--port", envvar="TECCTL_PORT", callback=option_check("--port"),
        help="Serial port or pyserial URL (/dev/ttyUSB0, socket://host:port, loop://); "
             "repeat it for several buses, one sweep of several modules.")] = None,
    address: Annotated[list[str] | None, typer.Option(
        "--address", help="Device address (MeCom, 0..255) or node id (CAN); several, "
                          "comma-separated (1,2,3), for modules on one bus: the i-th --address "
                          "is the i-th --port's (one for every port).")] = None,
    baud: BaudOpt = None,
    interface: InterfaceOpt = None,
    channel: ChannelOpt = None,
    timeout: TimeoutOpt = None,
    polarity: PolarityOpt = "normal",
    no_check: NoCheckOpt = False,
    current_limit: CurrentLimitOpt = 1.5,
    tc_min: TcMinOpt = -5.0,
    tc_max: TcMaxOpt = TC_MAX_DEFAULT,
    force: Annotated[bool, typer.Option(help="Overwrite a non-empty output directory.")] = False,
    resume: Annotated[Path | None, typer.Option(
        "--resume", help="Continue the interrupted sweep in this log directory: its whole runs "
                         "stay, the run it stopped in restarts from its start. The profile, "
                         "driver, module and limits must be the original sweep's.")] = None,
    db: DbOpt = None,
    station: StationOpt = None,
    lot: LotOpt = None,
    json_out: JsonOpt = False,
    station_file: StationFileOpt = None,
) -> None:
    """Drive an excitation profile through a driver and log every sample.

    The log (meta.json + samples.csv) is written as samples arrive; an interrupted sweep keeps what
    it took and is marked incomplete (``--resume DIR`` continues it). A sweep that never took a
    sample (the port did not open, the board failed its check) leaves nothing at ``--out``. A
    designed profile (``line``) first runs a short probe on the driver and designs the sweep for
    this module from it; the log's meta.json records both.

    Several modules at once (a station): ``--module SN1,SN2,SN3`` with their addresses on one
    bus (``--port P --address 1,2,3``) or several buses (``--port`` repeated); each module's log
    goes to ``OUT/<module>`` with its own record entry. Modules on one port take turns within
    the sample period (refused when their link time does not fit it); a module that fails stops
    alone, output off, and the exit is its error's.
    """
    from tecctl import api

    with error_edge():
        if duration is not None and duration <= 0:
            raise typer.BadParameter("--duration must be positive")
        # --module's callback made a list of it
        targets = station_targets(port, address, cast("list[str] | None", module))
        options: dict[str, Any] = dict(
            preset=preset, realtime=realtime, polarity=polarity, current_limit=current_limit,
            tc_min=tc_min, tc_max=tc_max, defect=defect, baud=baud, interface=interface,
            channel=channel, timeout=timeout)
        if len(targets) > 1:
            if resume is not None:
                raise ConfigError("--resume continues one module's sweep: give its --module "
                                  "alone")
            specs = [api.driver(driver, module=sn, port=p, address=a, **options)
                     for p, a, sn in targets]
            _excite_station(specs, profile, out, seed=seed, duration=duration, force=force,
                            check=not no_check, station=station, lot=lot, db=db,
                            json_out=json_out)
            return
        (one_port, one_address, one_module), = targets
        spec = api.driver(driver, module=one_module, port=one_port, address=one_address,
                          **options)
        # started by the first sample, so errors before the sweep runs are stderr's first line
        bar = Progress(TextColumn("[bold]excite[/] {task.description}"), BarColumn(),
                       TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                       TimeRemainingColumn(), console=err_console, transient=json_out,
                       disable=not err_console.is_terminal and json_out)
        task = bar.add_task("", total=None)  # the total is the profile's, known inside
        totals: list[int] = []

        def show(n: int, total: int, s: Any, i: float) -> None:
            if not totals:
                bar.start()
            totals[:] = [total]
            bar.update(task, completed=n, total=total,
                       description=f"t={s.t:8.1f}s Tc={s.tc:7.3f}°C I={i:+.3f}A")

        try:
            res = api.sweep(spec, profile, out, seed=seed, duration=duration, force=force,
                            resume=resume, check=not no_check, station=station, lot=lot,
                            record=db if db is not None else api.DEFAULT_RECORD,
                            progress=show, say=_say)
            if totals:
                bar.update(task, completed=totals[0])
        finally:
            if totals:  # a bar never started is not stopped (that prints a blank line off a tty)
                bar.stop()
        if json_out:
            print_json(res.to_dict(), command="excite")
        else:
            kept_runs = (f" after the log's {res.resumed_after_runs} whole runs"
                         if res.resumed_after_runs is not None else "")
            probed = f" after a {res.probe_s:.0f} s probe" if res.probe_s else ""
            out_console.print(f"wrote {res.samples} samples in {res.runs} runs "
                              f"({res.duration_s:.0f} s{probed}) to {res.path}{kept_runs}")


def _say(line: str) -> None:
    err_console.print(line, highlight=False)


def station_targets(ports: list[str] | None, addresses: list[str] | None,
                    modules: list[str] | None) -> list[tuple[str | None, int | None, str | None]]:
    """(port, address, module) of every module the options name. One --port (or none) with at
    most one address and one module: the single sweep. Several modules: on one port at the
    addresses given, or on several ports (the i-th --address list the i-th port's, or one list
    for every port; no --address: one module a port); without a port (the simulator) one
    module each. The modules are named in that order, port by port."""
    port_list: list[str | None] = list(ports) if ports else [None]
    addr_lists = [parse_addresses(a) for a in addresses] if addresses else None
    if addr_lists is None:
        pairs: list[tuple[str | None, int | None]] = [(p, None) for p in port_list]
        if ports is None and modules is not None:  # no link to share: one module each
            pairs = [(None, None)] * len(modules)
    elif len(addr_lists) == 1:
        pairs = [(p, a) for p in port_list for a in addr_lists[0]]
    elif len(addr_lists) == len(port_list):
        pairs = [(p, a) for p, lst in zip(port_list, addr_lists, strict=True) for a in lst]
    else:
        raise ConfigError(f"{len(addr_lists)} --address lists for {len(port_list)} --port: "
                          "give one list for every port, or one per port")
    if len(pairs) == 1 and (modules is None or len(modules) == 1):
        return [(*pairs[0], modules[0] if modules else None)]
    if modules is None or len(modules) != len(pairs):
        raise ConfigError(f"{len(pairs)} modules on the ports and addresses given, "
                          f"{len(modules or [])} serials in --module: a sweep of several "
                          "modules names each one (--module SN1,SN2,...)")
    return [(p, a, sn) for (p, a), sn in zip(pairs, modules, strict=True)]


def _excite_station(specs: list[Any], profile: str, out: Path | None, *, seed: int | None,
                    duration: float | None, force: bool, check: bool, station: str | None,
                    lot: str | None, db: str | None, json_out: bool) -> None:
    """Several modules at once (:func:`tecctl.station_sweep.sweep_station`): one line per module
    (or the ``excite station`` --json), then the first failure's error, if any."""
    from tecctl import api
    from tecctl.station_sweep import ModulesFailed, StationSummary, sweep_station

    if out is None:
        raise ConfigError("give --out DIR: each module's log goes to DIR/<module>")
    done: dict[str, int] = {}
    totals: dict[str, int] = {}
    bar = Progress(TextColumn("[bold]excite[/] {task.description}"), BarColumn(),
                   TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                   TimeRemainingColumn(), console=err_console, transient=json_out,
                   disable=not err_console.is_terminal and json_out)
    task = bar.add_task(f"{len(specs)} modules", total=None)

    def show(serial: str, n: int, total: int, s: Any, i: float) -> None:
        if not done:
            bar.start()
        done[serial], totals[serial] = n, total
        bar.update(task, completed=sum(done.values()), total=sum(totals.values()))

    failure: ModulesFailed | None = None
    try:
        res: StationSummary = sweep_station(
            specs, profile, out, seed=seed, duration=duration, force=force, check=check,
            station=station, lot=lot, record=db if db is not None else api.DEFAULT_RECORD,
            progress=show, say=_say)
    except ModulesFailed as exc:
        failure, res = exc, exc.summary
    finally:
        if done:
            bar.stop()
    if json_out:
        print_json(res.to_dict(), command="excite station")
    else:
        for m in res.modules:
            state = "complete" if m.complete else f"[red]failed[/] ({m.reason})"
            out_console.print(f"{m.serial} on {m.bus}: {m.samples} samples "
                              f"({m.duration_s:.0f} s{f' after a {m.probe_s:.0f} s probe' if m.probe_s else ''}, "
                              f"{m.writer.late_samples if m.writer else 0} late) to "
                              f"{m.log}: {state}", highlight=False)
    if failure is not None:
        raise failure
