"""``tecctl control``: run a controller in closed loop on one scenario and measure it."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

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
    err_console,
    error_edge,
    out_console,
    print_json,
)
from tecctl.commands.control_setup import metrics_table
from tecctl.inputs import MAX_DURATION_S, option_check
from tecctl.station import StationFileOpt


def control(
    controller: Annotated[str, typer.Option("--controller", "-c",
                                            help="auto (default: mpc when --model holds a "
                                                 "validated identified model, else autotuned-pid "
                                                 "with --gains, else the paper's pid; says which), "
                                                 "mpc, pid, is-pid, arxk+pid (PID with the "
                                                 "fit's default arxk surrogate; also pinn+pid, "
                                                 "nn+pid, physfeat+pid, arx+pid, ridge+pid), "
                                                 "ukf+ff+pid, ekf+ff+pid, autotuned-pid or "
                                                 "mpc-oracle (sim).")] = "auto",
    scenario: Annotated[str, typer.Option("--scenario", "-s",
                                          help="step, tracking, disturbance, … or a TOML path.")
                        ] = "step",
    model: Annotated[Path | None, typer.Option(
        help="Model directory from `tecctl fit` (a PINN/NN artifact, or a directory holding "
             "pinn/ and nn/ from `fit --model both`); default with --module: that module's "
             "current accepted model in the calibration record. A model fitted on another "
             "module is refused (--force-model).")] = None,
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
    station_file: StationFileOpt = None,
    gains: Annotated[Path | None, typer.Option(
        help="autotuned-pid: gains file from `tecctl tune` (without it the module is tuned and "
             "checked first, on the same driver and options as the run).")] = None,
    no_supervisor: Annotated[bool, typer.Option(
        "--no-supervisor", help="Run the controller raw, without the online supervisor that "
                                "switches to a safe PID when the loop goes wrong.")] = False,
    adapt: Annotated[bool, typer.Option(
        "--adapt", help="Adapt the controller's closed-form surrogate (arxk/arx hybrids) online "
                        "from the loop's data (gated, validated, rolled back when worse; every "
                        "accepted update a model version in the record). Other controllers: "
                        "the drift monitor only. The drift monitor runs with or without it "
                        "whenever the module's fitted model is known.")] = False,
    aging: Annotated[str | None, typer.Option(
        help="sim: the module ages by this profile (contact-creep, electrical, laser-wear, "
             "combined).")] = None,
    hours: Annotated[float | None, typer.Option(
        callback=option_check("--hours", ge=0, le=1e6),
        help="sim: the module's operating hours at the start (aged to them).")] = None,
    overshoot_mk: Annotated[float | None, typer.Option(
        callback=option_check("--overshoot-mk", gt=5, le=1e6, why="must be > 5 (the MPC keeps 5 mK for model error)"),
        help="mpc: constrain the predicted overshoot of a setpoint step to this many mK "
             "(minus a 5 mK model-error margin); default unconstrained.")] = None,
    force_model: Annotated[bool, typer.Option(
        "--force-model", help="Run --model even when it was fitted on another module than "
                              "--module.")] = False,
    period: Annotated[str, typer.Option(
        "--period", callback=option_check("--period"),
        help="Control period: auto (default: 10 ms on the simulator; on a board the fastest "
             "period its link sustains, said on stderr) or seconds. A period the link cannot "
             "carry is refused.")] = "auto",
) -> None:
    """Run a controller in closed loop (100 Hz on the simulator; on a board at the fastest period
    its link carries) against the simulator or a board, and measure it.

    Metrics (see README): steady-state error, settling time (±10 mK and 2 % bands), RMSE,
    stability (peak-to-peak), overshoot, peak disturbance deviation and recovery time.
    """
    from tecctl import api

    with error_edge():
        names = [c.strip() for c in compare.split(",")] if compare else [controller]
        spec = api.driver(driver, module=module, preset=preset, realtime=realtime,
                          polarity=polarity, current_limit=current_limit, tc_min=tc_min,
                          tc_max=tc_max, port=port, address=address, baud=baud,
                          interface=interface, channel=channel, timeout=timeout)
        with _row_bars(tune_rows=not json_out and err_console.is_terminal) as (progress, tuning):
            run = api.control(spec, controller, scenario, compare=names if compare else None,
                              model=model, force_model=force_model, estimator=estimator,
                              meas_noise_mk=meas_noise_mk, q_dist=q_dist, q_boost=q_boost,
                              gains=gains, supervisor=not no_supervisor,
                              overshoot_mk=overshoot_mk, period=period, preroll=preroll,
                              seed=seed, log=log, force=force, plot=plot, check=not no_check,
                              adapt=adapt, aging=aging, hours=hours, station=station, lot=lot,
                              record=db if db is not None else api.DEFAULT_RECORD,
                              progress=progress, tune_progress=tuning, say=_say)
        _report(run, json_out)
        if run.exit_code:
            raise typer.Exit(run.exit_code)


def _say(line: str) -> None:
    err_console.print(line, highlight=False)


RowFn = Callable[[str, float, float, float, float], None]
PhaseFn = Callable[[str, float], None]


@contextmanager
def _row_bars(tune_rows: bool) -> Iterator[tuple[RowFn, PhaseFn | None]]:
    """One transient progress row on stderr per controller run, from its first cycle; with
    ``tune_rows`` (a terminal, no --json) also one per phase of a tune before a run (the relay
    test, each closed-loop check, the gain search: a minute or more). One rich display serves
    both: a --compare row may tune while an earlier row's bar is still up."""
    bar = Progress(TextColumn("[bold]{task.fields[label]}[/] {task.description}"), BarColumn(),
                   TimeElapsedColumn(), console=err_console, transient=True)
    rows: dict[str, TaskID] = {}
    phases: dict[str, TaskID] = {}
    started = [False]

    def start() -> None:
        if not started[0]:
            bar.start()
            started[0] = True

    def show(label: str, t: float, duration: float, tc: float, u: float) -> None:
        start()
        if label not in rows:
            for done in phases.values():  # the tune is over once a run starts
                bar.remove_task(done)
            phases.clear()
            rows[label] = bar.add_task("", total=duration, label=label)
        bar.update(rows[label], completed=t, description=f"t={t:6.1f}s Tc={tc:7.3f}°C "
                                                         f"I={u:+.3f}A")

    def phase(name: str, fraction: float) -> None:
        start()
        if name not in phases:
            for done in phases.values():  # the phases run one after the other
                bar.update(done, completed=1.0)
            phases[name] = bar.add_task(name, total=1.0, label="tune")
        bar.update(phases[name], completed=fraction)

    try:
        yield show, phase if tune_rows else None
    finally:
        if started[0]:  # a bar never started is not stopped (that prints a blank line off a tty)
            bar.stop()


def _report(run: Any, json_out: bool) -> None:
    """The table or ``--json`` of a run (:class:`tecctl.api.ControlSummary`)."""
    rows, results, scen = run.rows, run.results, run.scenario
    if json_out:
        print_json(run.to_dict(), command="control")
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
