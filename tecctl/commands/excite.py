"""``tecctl excite``: drive an excitation profile and log the cold-side response."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from tecctl.commands.common import (
    SEED,
    TC_MAX_DEFAULT,
    AddressOpt,
    BaudOpt,
    ChannelOpt,
    CurrentLimitOpt,
    DbOpt,
    DriverOpt,
    InterfaceOpt,
    JsonOpt,
    LotOpt,
    ModuleOpt,
    NoCheckOpt,
    PolarityOpt,
    PortOpt,
    PresetOpt,
    RealtimeOpt,
    StationOpt,
    TcMaxOpt,
    TcMinOpt,
    TimeoutOpt,
    build_driver,
    err_console,
    error_edge,
    make_limits,
    out_console,
    print_json,
    stop_reason,
)
from tecctl.errors import DatabaseError, LimitTrip, TecctlError
from tecctl.inputs import option_check


def excite(
    out: Annotated[Path, typer.Option("--out", "-o", help="Log directory to write.")],
    profile: Annotated[str, typer.Option("--profile", "-p",
                                         help="Profile name (see `tecctl profiles`) or TOML path.")
                       ] = "calibration",
    driver: DriverOpt = "sim",
    module: ModuleOpt = None,
    preset: PresetOpt = "paper",
    defect: Annotated[str | None, typer.Option(
        help="Simulator only: a deliberately broken module (weak-sink, sensor-offset, high-r, "
             "weak-bond; tecctl.plant.defects).")] = None,
    duration: Annotated[float | None, typer.Option(callback=option_check("--duration", gt=0, le=1e9),
        help="Cap the total duration (s).")] = None,
    seed: Annotated[int | None, typer.Option(callback=SEED,
        help="Override the profile's seed.")] = None,
    realtime: RealtimeOpt = False,
    port: PortOpt = None,
    address: AddressOpt = None,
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
    db: DbOpt = None,
    station: StationOpt = None,
    lot: LotOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Drive an excitation profile through a driver and log every sample.

    The log (meta.json + samples.csv) is written as samples arrive; an interrupted sweep keeps what
    it took and is marked incomplete.
    """
    from tecctl.driver import get_driver_class
    from tecctl.log.writer import LogWriter
    from tecctl.profiles import load_profile
    from tecctl.sweep import SENSOR_COLUMNS, run_sweep

    with error_edge():
        if duration is not None and duration <= 0:
            raise typer.BadParameter("--duration must be positive")
        limits = make_limits(current_limit, tc_min, tc_max)
        prof = load_profile(profile, seed=seed, duration=duration, max_current=current_limit)
        cls = get_driver_class(driver)
        drv = build_driver(cls, limits, preset=preset, module=module, seed=prof.seed,
                           realtime=realtime, defect=defect, polarity=polarity, port=port,
                           address=address, baud=baud,
                           interface=interface, channel=channel, timeout=timeout)
        from tecctl.db import open_db, sweep_sha256, try_record

        record = open_db(db)  # fail fast on an unreadable or newer-schema calibration record
        meta = {
            "kind": "sweep", "module": module, "driver": driver, "preset": preset if cls.simulated else None,
            "defect": defect,
            "profile": prof.name, "profile_source": prof.source, "profile_seed": prof.seed,
            "sample_period_s": prof.sample_period, "limits": limits.__dict__,
        }
        writer = LogWriter(out, meta, with_truth=cls.simulated, force=force,
                           extra_columns=list(SENSOR_COLUMNS))
        n_total = sum(len(r.current) for r in prof.runs)
        complete, reason = False, "interrupted"
        try:
            with drv:
                writer.meta["device"] = drv.describe()
                from tecctl.commands.check import check_board

                checked = check_board(drv, skip=no_check)
                if checked is not None:
                    writer.meta["check"] = checked.to_dict()
                with Progress(TextColumn("[bold]excite[/] {task.description}"), BarColumn(),
                              TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                              TimeRemainingColumn(), console=err_console, transient=json_out,
                              disable=not err_console.is_terminal and json_out) as bar:
                    task = bar.add_task("", total=n_total)

                    def show(n: int, s: object, i: float) -> None:
                        bar.update(task, completed=n,
                                   description=f"t={s.t:8.1f}s Tc={s.tc:7.3f}°C I={i:+.3f}A")  # type: ignore[attr-defined]

                    res = run_sweep(drv, prof, writer, progress=show)
                    bar.update(task, completed=n_total)
            complete, reason = True, "completed"
        except LimitTrip as exc:
            reason = f"limit trip: {exc}"
            raise
        except TecctlError as exc:
            reason = f"{type(exc).__name__}: {exc}"
            raise
        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP (common.stop_signals)
            reason = stop_reason(exc)
            raise
        except Exception as exc:
            reason = f"unexpected {type(exc).__name__}: {exc}"
            raise
        finally:
            writer.close(complete, reason, extra={"clamped_commands": drv.clamped_commands})
            kept = writer.path  # OUT, or beside it when an incomplete run did not replace it
            _, why = try_record(record, "excite", serial=module, station=station, lot=lot,
                                status="ok" if complete else "failed",
                                error=None if complete else reason, log_path=kept,
                                log_sha256=sweep_sha256(kept),
                                metrics={"samples": writer.n_samples},
                                details={"driver": driver, "profile": prof.name,
                                         "profile_seed": prof.seed, "preset": meta["preset"]})
            if record is not None:
                record.close()
            if not complete:
                if why is not None:  # the run's own error is the one line; this one is extra
                    err_console.print(f"[yellow]warning: sweep not recorded in the calibration "
                                      f"record: {why}[/]")
                left = "" if kept == out else f"; {out} left as it was"
                err_console.print(f"[yellow]{writer.n_samples} samples kept in {kept} "
                                  f"(marked incomplete){left}[/]")
        if why is not None:  # a sweep the record does not know is a lost record: fail
            raise DatabaseError(f"sweep written to {out} but not recorded in the calibration "
                                f"record: {why}")
        summary = {"path": str(out), "samples": res.samples, "runs": res.runs,
                   "duration_s": round(res.duration_s, 3), "driver": driver, "module": module,
                   "profile": prof.name, "complete": True}
        if json_out:
            print_json(summary)
        else:
            out_console.print(f"wrote {res.samples} samples in {res.runs} runs "
                              f"({res.duration_s:.0f} s) to {out}")
