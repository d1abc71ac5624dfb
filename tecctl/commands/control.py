"""``tecctl control``: run a controller in closed loop on one scenario and measure it."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tecctl.commands.common import (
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
from tecctl.errors import ConfigError, LimitTrip, TecctlError


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.2f}"
    return str(v)


def metrics_table(title: str, rows: dict[str, dict[str, Any]]) -> Table:
    from tecctl.control.metrics import METRIC_COLUMNS

    cols = [*METRIC_COLUMNS, ("compute_p50_ms", "Compute p50 (ms)")]
    present = [(k, h) for k, h in cols if any(k in r for r in rows.values())]
    t = Table(title=title)
    t.add_column("controller")
    for _, h in present:
        t.add_column(h, justify="right")
    for name, r in rows.items():
        t.add_row(name, *(_fmt(r.get(k, float("nan"))) for k, _ in present))
    return t


def control(
    controller: Annotated[str, typer.Option("--controller", "-c",
                                            help="mpc (default: tecctl's best, see "
                                                 "benchmarks/reports/baselines.md), pid, is-pid, "
                                                 "<surrogate>+pid (pinn, nn, physfeat, arxk, arx, "
                                                 "ridge), ukf+ff+pid, ekf+ff+pid, autotuned-pid "
                                                 "or mpc-oracle (sim).")] = "mpc",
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
        help="Estimator measurement noise (mK, 1 sigma); default the sim sensor's 2 mK.")] = 2.0,
    q_dist: Annotated[float | None, typer.Option(
        help="Estimator process noise of the heat-load disturbance random walk (W/sqrt(s)); "
             "default 3e-3, for mpc 3e-4 (its filter is adaptive).")] = None,
    q_boost: Annotated[float | None, typer.Option(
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
    current_limit: CurrentLimitOpt = 1.5,
    tc_min: TcMinOpt = -5.0,
    tc_max: TcMaxOpt = 85.0,
    seed: Annotated[int, typer.Option(help="Sensor-noise seed on sim.")] = 0,
    preroll: Annotated[float, typer.Option(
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
        help="autotuned-pid: gains file from `tecctl tune` (on sim, without it the module is "
             "tuned first, on the same driver and options as the run).")] = None,
) -> None:
    """Run a controller in closed loop at 100 Hz against the simulator or a board, and measure it.

    Metrics (see README): steady-state error, settling time (±10 mK and 2 % bands), RMSE,
    stability (peak-to-peak), overshoot, peak disturbance deviation and recovery time.
    """
    from tecctl.control.build import build_controller
    from tecctl.control.loop import CONTROL_COLUMNS, run_closed_loop
    from tecctl.control.plantcontrols import require_plant_controls
    from tecctl.control.scenarios import load_scenario
    from tecctl.driver import get_driver_class
    from tecctl.log.writer import LogWriter

    with error_edge():
        names = [c.strip() for c in compare.split(",")] if compare else [controller]
        scen = load_scenario(scenario)
        limits = make_limits(current_limit, tc_min, tc_max)
        cls = get_driver_class(driver)
        from tecctl.db import artifact_sha256, open_db, try_record

        record = open_db(db)  # fail fast on an unreadable or newer-schema calibration record

        def make_driver() -> Any:
            return build_driver(cls, limits, preset=preset, module=module, seed=seed,
                                realtime=realtime, port=port, address=address, baud=baud,
                                interface=interface, channel=channel, timeout=timeout)

        require_plant_controls(scen, make_driver())  # before anything runs or is tuned
        resources = controller_resources(names, model, estimator, meas_noise_mk, q_dist, q_boost,
                                         gains, cls.simulated, preset, module, make_driver)
        results: dict[str, Any] = {}
        for name in names:
            ctrl = build_controller(name, resources)
            label = ctrl.name  # with --estimator: NAME+ukf
            drv = make_driver()
            writer = None
            if log is not None:
                path = log / label.replace("+", "_") if len(names) > 1 else log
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
                    res = run_closed_loop(drv, ctrl, scen, writer=writer, progress=show,
                                          preroll_s=0.0 if cls.simulated else preroll)
                complete, reason = True, "completed"
            except LimitTrip as exc:
                reason = f"limit trip: {exc}"
                raise
            except TecctlError as exc:
                reason = f"{type(exc).__name__}: {exc}"
                raise
            except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP (issue 15)
                reason = stop_reason(exc)
                raise
            except Exception as exc:  # a bug: keeps its traceback, but the log says what ended it
                reason = f"unexpected {type(exc).__name__}: {exc}"
                raise
            finally:
                if writer is not None:
                    writer.close(complete, reason)
                    if not complete:
                        err_console.print(f"[yellow]{writer.n_samples} samples kept in "
                                          f"{writer.path} (marked incomplete)[/]")
            results[label] = res
        rows = {n: {**r.metrics, **r.timing()} for n, r in results.items()}
        _, why = try_record(record, "control", serial=module, station=station, lot=lot,
                            model_path=model, model_sha256=artifact_sha256(model) if model else None,
                            metrics=rows, details={"scenario": scen.name, "driver": driver,
                                                   "controllers": list(rows), "log": str(log)})
        if why is not None:
            err_console.print(f"[yellow]warning: run not recorded in the calibration record: {why}[/]")
        if plot is not None:
            from tecctl.control.plots import plot_runs

            plot_runs(results, f"{scen.name} on {driver} {module or preset}", plot)
        if json_out:
            print_json({"scenario": scen.name, "driver": driver, "module": module,
                        "controllers": rows, **estimator_json(resources)})
        else:
            out_console.print(metrics_table(f"{scen.name} — {scen.description}", rows))
            worst = max(results.values(), key=lambda r: r.timing()["jitter_p99_ms"]).timing()
            out_console.print(f"[dim]scored on {next(iter(rows.values()))['scored_on']}; cycle-start jitter "
                              f"p50 {worst['jitter_p50_ms']:.3f} ms, p99 "
                              f"{worst['jitter_p99_ms']:.3f} ms; overruns "
                              f"{sum(int(r.overruns) for r in results.values())}[/]")
            est = [f"{n} Tm {r['tm_est_rmse_mk']:.2f} / Th {r['th_est_rmse_mk']:.2f}"
                   for n, r in rows.items() if "tm_est_rmse_mk" in r]
            if est:
                out_console.print(f"[dim]hidden-node estimation RMSE vs the true nodes (mK): "
                                  f"{'; '.join(est)}[/]")


def estimator_json(resources: Any) -> dict[str, Any]:
    """The estimator settings of a run that used one (the ``--json`` "estimator" entry)."""
    if resources.greybox is None:
        return {}
    return {"estimator": resources.noise.kwargs()}


def controller_resources(names: list[str], model: Path | None, estimator: str | None,
                         meas_noise_mk: float, q_dist: float | None, q_boost: float | None,
                         gains: Path | None, simulated: bool, preset: str, module: str | None,
                         make_driver: Any) -> Any:
    """What the registry says ``names`` need: from the model directory, ``--gains`` (on sim
    without it, a relay tune on the run's own driver and options) and, on sim, the oracle."""
    from tecctl.control.registry import GAINS, ORACLE, requirements
    from tecctl.control.resources import load_model_resources, noise_options

    needs = requirements(names, estimator)
    res = load_model_resources(needs, model, estimator,
                               noise_options(meas_noise_mk, q_dist, q_boost))
    if GAINS in needs:
        from tecctl.control.autotune import TuneResult

        if gains is not None:
            res.tuning = TuneResult.load(gains)
        elif simulated:
            err_console.print(f"[dim]autotuned-pid: no --gains; running the relay test on sim "
                              f"{module or preset} first (AMIGO)[/]")
            res.tuning = tune_on_driver(make_driver(), preset, module)
        else:
            raise ConfigError("autotuned-pid needs --gains FILE (run `tecctl tune` on the board)")
    if ORACLE in needs:
        if not simulated:
            raise ConfigError("mpc-oracle uses the simulator's true module parameters; sim only")
        from tecctl.plant.params import module_params

        res.oracle = module_params(preset, module)
    return res


def tune_on_driver(drv: Any, preset: str | None, module: str | None, method: str = "relay",
                   rule: str = "amigo", setpoint: float = 25.0) -> Any:
    """Autotune on ``drv`` (not yet open; opened and closed here, output off on every way out)."""
    from tecctl.control.autotune import autotune

    with drv:
        res = autotune(drv, method, rule, setpoint)
    res.test["module"] = module
    res.test["preset"] = preset
    return res
