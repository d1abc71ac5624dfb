"""``tecctl control``: run a controller in closed loop on one scenario and measure it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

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
from tecctl.commands.control_setup import (
    check_model_needs,
    controller_resources,
    estimator_json,
    metrics_table,
)
from tecctl.errors import ConfigError, LimitTrip, TecctlError
from tecctl.inputs import MAX_DURATION_S, option_check


def control(
    controller: Annotated[str, typer.Option("--controller", "-c",
                                            help="auto (default: mpc when --model holds a "
                                                 "validated identified model, else autotuned-pid "
                                                 "with --gains, else the paper's pid; says which), "
                                                 "mpc, pid, is-pid, "
                                                 "<surrogate>+pid (pinn, nn, physfeat, arxk, arx, "
                                                 "ridge), ukf+ff+pid, ekf+ff+pid, autotuned-pid "
                                                 "or mpc-oracle (sim).")] = "auto",
    scenario: Annotated[str, typer.Option("--scenario", "-s",
                                          help="step, tracking, disturbance, … or a TOML path.")
                        ] = "step",
    model: Annotated[Path | None, typer.Option(
        help="Model directory from `tecctl fit` (a PINN/NN artifact, or a directory holding "
             "pinn/ and nn/ from `fit --model both`).")] = None,
    compare: Annotated[str | None, typer.Option(
        help="Comma-separated controllers run on the same plant, side by side.")] = None,
    estimator: Annotated[str | None, typer.Option(
        help="ukf or ekf: run the controllers (pid, pinn+pid, …) on the estimator's "
             "filtered Tc (rows 'NAME+ukf'); mpc filters with it instead of its own EKF (one "
             "filter, row 'mpc+ukf'); ukf+ff+pid / ekf+ff+pid take only their own kind. Needs "
             "--model with a grey-box model.")] = None,
    meas_noise_mk: Annotated[float, typer.Option(
        callback=option_check("--meas-noise-mk", gt=0, le=1e4),
        help="Estimator measurement noise (mK, 1 sigma); default the sim sensor's 2 mK.")] = 2.0,
    q_dist: Annotated[float | None, typer.Option(
        callback=option_check("--q-dist", gt=0, le=1e3),
        help="Estimator process noise of the heat-load disturbance random walk (W/sqrt(s)); "
             "default 3e-3, for mpc 3e-4 (its filter is adaptive).")] = None,
    q_boost: Annotated[float | None, typer.Option(
        callback=option_check("--q-boost", ge=1, le=1e6),
        help="Innovation-adaptive process noise: the most the estimator may scale its noise "
             "amplitudes when the innovations outgrow their spread (1 = fixed Q); default 1, "
             "for mpc 100.")] = None,
    driver: DriverOpt = "sim",
    module: ModuleOpt = None,
    preset: PresetOpt = "paper",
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
    seed: Annotated[int, typer.Option(callback=SEED,
        help="Sensor-noise seed on sim.")] = 0,
    preroll: Annotated[float, typer.Option(
        callback=option_check("--preroll", ge=0, le=MAX_DURATION_S),
        help="Seconds to hold the initial setpoint before a run on real boards (unlogged).")] = 60.0,
    plot: Annotated[Path | None, typer.Option(help="Write the Fig. 5-7 style plot (PNG).")] = None,
    log: Annotated[Path | None, typer.Option(help="Log directory (one per controller with --compare).")
                   ] = None,
    force: Annotated[bool, typer.Option(help="Overwrite existing log directories.")] = False,
    db: DbOpt = None,
    station: StationOpt = None,
    lot: LotOpt = None,
    json_out: JsonOpt = False,
    gains: Annotated[Path | None, typer.Option(
        help="autotuned-pid: gains file from `tecctl tune` (without it the module is tuned and "
             "checked first, on the same driver and options as the run).")] = None,
    no_supervisor: Annotated[bool, typer.Option(
        "--no-supervisor", help="Run the controller raw, without the online supervisor that "
                                "switches to a safe PID when the loop goes wrong.")] = False,
    overshoot_mk: Annotated[float | None, typer.Option(
        callback=option_check("--overshoot-mk", gt=5, le=1e6, why="must be > 5 (the MPC keeps 5 mK for model error)"),
        help="mpc: constrain the predicted overshoot of a setpoint step to this many mK "
             "(minus a 5 mK model-error margin); default unconstrained.")] = None,
) -> None:
    """Run a controller in closed loop at 100 Hz against the simulator or a board, and measure it.

    Metrics (see README): steady-state error, settling time (±10 mK and 2 % bands), RMSE,
    stability (peak-to-peak), overshoot, peak disturbance deviation and recovery time.
    """
    from tecctl.control.build import build_controller
    from tecctl.control.plantcontrols import require_plant_controls
    from tecctl.control.scenarios import load_scenario
    from tecctl.driver import get_driver_class

    with error_edge():
        names = [c.strip() for c in compare.split(",")] if compare else [controller]
        scen = load_scenario(scenario)
        limits = make_limits(current_limit, tc_min, tc_max)
        cls = get_driver_class(driver)
        from tecctl.db import artifact_sha256, open_db, try_record

        record = open_db(db)  # fail fast on an unreadable or newer-schema calibration record

        def make_driver() -> Any:
            return build_driver(cls, limits, preset=preset, module=module, seed=seed,
                                realtime=realtime, polarity=polarity, port=port, address=address, baud=baud,
                                interface=interface, channel=channel, timeout=timeout)

        require_plant_controls(scen, make_driver())  # before anything runs or is tuned
        if overshoot_mk is not None and not overshoot_mk > 5.0:
            raise ConfigError("--overshoot-mk must be > 5 (the MPC keeps 5 mK for model error)")
        # what --model must provide is known before the board is touched: a missing option is
        # a usage error (exit 2), not a commissioning run first
        check_model_needs(names, model, estimator)
        if not cls.simulated and not no_check:  # before anything (a tune included) drives it
            from tecctl.commands.check import check_board

            with make_driver() as board:
                check_board(board)

        def resources_for(row: list[str]) -> Any:
            res = controller_resources(row, model, estimator, meas_noise_mk, q_dist, q_boost,
                                       gains, cls.simulated, preset, module, make_driver)
            res.overshoot_mk = overshoot_mk
            return res

        compared = len(names) > 1
        # one row that cannot run (a refused model, a trip) must not cost the others theirs
        resources = None if compared else resources_for(names)
        results: dict[str, Any] = {}
        failed: dict[str, dict[str, Any]] = {}
        chosen: dict[str, Any] = {}
        for name in names:
            try:
                row_res = resources_for([name]) if compared else resources
                resources = row_res
                label, res = _run_row(name, row_res, build_controller, make_driver, scen,
                                      log, len(names), module, driver, preset, cls, limits,
                                      force, preroll, chosen, not no_supervisor)
            except TecctlError as exc:
                if not compared:
                    raise
                failed[name] = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}",
                                "exit_code": exc.exit_code}
                err_console.print(f"[yellow]warning: {name}: {exc}[/]", highlight=False)
                continue
            results[label] = res
        rows: dict[str, dict[str, Any]] = {
            n: {"status": "ok", **r.metrics, **r.timing(),
                **({"supervisor_events": r.supervisor_events} if not no_supervisor else {})}
            for n, r in results.items()}
        rows.update(failed)
        _record_and_report(rows, results, record, try_record, artifact_sha256, model, module,
                           station, lot, scen, driver, log, plot, json_out, resources, chosen,
                           f"{scen.name} on {driver} {module or preset}")
        if failed:
            raise typer.Exit(max(int(f["exit_code"]) for f in failed.values()))


def _run_row(name: str, resources: Any, build_controller: Any, make_driver: Any, scen: Any,
             log: Path | None, n_rows: int, module: str | None, driver: str, preset: str,
             cls: Any, limits: Any, force: bool, preroll: float, chosen: dict[str, Any],
             supervise: bool) -> tuple[str, Any]:
    """Build ``name`` and run it once on a fresh driver; returns (label, LoopResult)."""
    from tecctl.control.build import choose_auto
    from tecctl.control.loop import CONTROL_COLUMNS, run_closed_loop
    from tecctl.control.registry import AUTO
    from tecctl.log.writer import LogWriter

    if name == AUTO:
        used, why = choose_auto(resources)
        chosen[AUTO] = {"controller_used": used, "fallback_reason": why}
        if why is not None:
            err_console.print(f"[yellow]auto: running {used}, not mpc: {why}[/]", highlight=False)
    ctrl = build_controller(name, resources)
    label = ctrl.name  # with --estimator: NAME+ukf
    if supervise:
        from tecctl.control.base import Gains
        from tecctl.control.supervisor import Supervisor

        tuned = resources.tuning
        safe = None if tuned is None else Gains(tuned.kp, tuned.ki, tuned.kd, tuned.limit_a)
        ctrl = Supervisor(ctrl, safe, safe_name="pid" if tuned is None else "autotuned-pid",
                          disturbance_windows=tuple((d.start, d.start + d.duration)
                                                    for d in scen.disturbances))
    drv = make_driver()
    writer = None
    if log is not None:
        path = log / label.replace("+", "_") if n_rows > 1 else log
        writer = LogWriter(path, {
            "kind": "control", "module": module, "driver": driver, "controller": label,
            "preset": preset if cls.simulated else None, "scenario": scen.to_dict(),
            "sample_period_s": 0.01, "limits": limits.__dict__,
        }, with_truth=cls.simulated, force=force, extra_columns=CONTROL_COLUMNS)
    complete, reason = False, "interrupted"
    try:
        with drv, Progress(TextColumn(f"[bold]{label}[/] {{task.description}}"), BarColumn(),
                           TimeElapsedColumn(), console=err_console,
                           transient=True) as bar:
            task = bar.add_task("", total=scen.duration)

            def show(t: float, tc: float, u: float, task: Any = task) -> None:
                bar.update(task, completed=t,
                           description=f"t={t:6.1f}s Tc={tc:7.3f}°C I={u:+.3f}A")

            if writer is not None:
                writer.meta["device"] = drv.describe()
                if name == AUTO:
                    writer.meta.update(chosen[AUTO])
            res = run_closed_loop(drv, ctrl, scen, writer=writer, progress=show,
                                  preroll_s=0.0 if cls.simulated else preroll)
        complete, reason = True, "completed"
    except LimitTrip as exc:
        reason = f"limit trip: {exc}"
        raise
    except TecctlError as exc:
        reason = f"{type(exc).__name__}: {exc}"
        raise
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP (tecctl.commands.common)
        reason = stop_reason(exc)
        raise
    except Exception as exc:  # a bug: keeps its traceback, but the log says what ended it
        reason = f"unexpected {type(exc).__name__}: {exc}"
        raise
    finally:
        events = list(getattr(ctrl, "events", []))
        for ev in events:
            err_console.print(f"[yellow]warning: supervisor: {label} -> {ev['to']} at "
                              f"t={ev['t_s']:.2f} s: {ev['reason']}[/]", highlight=False)
        if writer is not None:
            if supervise:
                writer.meta["supervisor_events"] = events
            writer.close(complete, reason)
            if not complete:
                err_console.print(f"[yellow]{writer.n_samples} samples kept in "
                                  f"{writer.path} (marked incomplete)[/]")
    return label, res


def _record_and_report(rows: dict[str, dict[str, Any]], results: dict[str, Any], record: Any,
                       try_record: Any, artifact_sha256: Any, model: Path | None,
                       module: str | None, station: str | None, lot: str | None, scen: Any,
                       driver: str, log: Path | None, plot: Path | None, json_out: bool,
                       resources: Any, chosen: dict[str, Any], plot_title: str) -> None:
    """The calibration record, the plot and the table or ``--json`` of a run."""
    _, why = try_record(record, "control", serial=module, station=station, lot=lot,
                        model_path=model, model_sha256=artifact_sha256(model) if model else None,
                        metrics=rows, details={"scenario": scen.name, "driver": driver,
                                               "controllers": list(rows), "log": str(log)})
    if why is not None:
        err_console.print(f"[yellow]warning: run not recorded in the calibration record: {why}[/]")
    if plot is not None and results:
        from tecctl.control.plots import plot_runs

        plot_runs(results, plot_title, plot)
    if json_out:
        print_json({"scenario": scen.name, "driver": driver, "module": module,
                    "controllers": rows, **chosen.get("auto", {}),
                    **(estimator_json(resources) if resources is not None else {})})
    else:
        out_console.print(metrics_table(f"{scen.name} — {scen.description}", rows))
        if not results:
            return
        worst = max(results.values(), key=lambda r: r.timing()["jitter_p99_ms"]).timing()
        scored = next(r for r in rows.values() if "scored_on" in r)["scored_on"]
        out_console.print(f"[dim]scored on {scored}; cycle-start jitter "
                          f"p50 {worst['jitter_p50_ms']:.3f} ms, p99 "
                          f"{worst['jitter_p99_ms']:.3f} ms; overruns "
                          f"{sum(int(r.overruns) for r in results.values())}[/]")
        est = [f"{n} Tm {r['tm_est_rmse_mk']:.2f} / Th {r['th_est_rmse_mk']:.2f}"
               for n, r in rows.items() if "tm_est_rmse_mk" in r]
        if est:
            out_console.print(f"[dim]hidden-node estimation RMSE vs the true nodes (mK): "
                              f"{'; '.join(est)}[/]")
