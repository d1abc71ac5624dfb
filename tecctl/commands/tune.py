"""``tecctl tune``: auto-tune a PID on the module (relay or step test, or a SOPDT identified from
a sweep log), check it in closed loop on the same driver, detuning until it passes, and store the
gains with their check (nothing is written when no try passes: exit 5)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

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
    step_bars,
)
from tecctl.inputs import MAX_DURATION_S, TEMP_RANGE, option_check
from tecctl.station import StationFileOpt


def tune(
    out: Annotated[Path, typer.Option("--out", "-o", help="Gains file to write (JSON).")],
    method: Annotated[str, typer.Option(help="relay (Åström–Hägglund, with hysteresis) or step "
                                             "(open-loop step, FOPDT fit).")] = "relay",
    rule: Annotated[str | None, typer.Option(
        help="amigo (PID, setpoint weight) or simc (Skogestad: PI on a FOPDT, PID on a SOPDT); "
             "default amigo, simc with --from-log.")] = None,
    from_log: Annotated[Path | None, typer.Option(
        help="Identify a SOPDT from this sweep log (`tecctl excite`; or a directory of logs) "
             "instead of a relay/step test; the gains are still checked on --driver.")] = None,
    check_step: Annotated[float, typer.Option(
        callback=option_check("--check-step", ge=-20, le=20),
        help="The closed-loop check's setpoint step (K): setpoint -> +step -> back.")] = 1.0,
    check_tries: Annotated[int, typer.Option(
        callback=option_check("--check-tries", ge=1, le=100),
        help="Checks before giving up, each detuned by --detune from the last.")] = 6,
    detune: Annotated[float, typer.Option(
        callback=option_check("--detune", gt=0, lt=1),
        help="Detune factor per failed check: Kp, Kd x f; Ti / f.")] = 0.7,
    setpoint: Annotated[float, typer.Option(callback=option_check("--setpoint", ge=TEMP_RANGE[0], le=TEMP_RANGE[1]),
        help="Temperature (°C) the test runs at.")] = 25.0,
    relay_a: Annotated[float, typer.Option(callback=option_check("--relay-a", gt=0, le=100),
        help="Relay amplitude (A) around the bias.")] = 0.3,
    hysteresis_mk: Annotated[float, typer.Option(callback=option_check("--hysteresis-mk", gt=0, le=1e4),
        help="Relay hysteresis (mK); keep it above "
                                                      "~4x the sensor noise.")] = 10.0,
    preroll: Annotated[float, typer.Option(
        callback=option_check("--preroll", ge=0, le=MAX_DURATION_S),
        help="Seconds a board holds the setpoint before the test (the simulator settles).")
                       ] = 60.0,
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
    search: Annotated[bool, typer.Option(
        help="After the rule's gains pass, search 2-DOF PID gains in closed loop on the same "
             "driver (tecctl's `searched-pid`, what `control -c auto` prefers over the rule's); "
             "each trial is a 31 s setpoint pattern on a board.")] = True,
    search_evals: Annotated[int, typer.Option(
        callback=option_check("--search-evals", ge=0, le=100_000),
        help="Trials the search may run on the driver (about 31 s each on a board).")] = 150,
    force: Annotated[bool, typer.Option(help="Overwrite an existing gains file.")] = False,
    json_out: JsonOpt = False,
    station_file: StationFileOpt = None,
    db: DbOpt = None,
    station: StationOpt = None,
    lot: LotOpt = None,
    period: Annotated[str, typer.Option(
        "--period", callback=option_check("--period"),
        help="Control period of the test, the check and the search: auto (default: 10 ms on "
             "the simulator; on a board the fastest period its link sustains, said on stderr) "
             "or seconds. The gains file records it: `control` runs them at that period only.")
                      ] = "auto",
) -> None:
    """Identify the module (relay or step test through the driver, or --from-log a sweep), derive
    PID gains by a documented rule (AMIGO or SIMC), and check them with a closed-loop step on the
    same driver, detuning until the loop settles into ±10 mK with small overshoot and no
    sustained oscillation; only gains that passed are written (else exit 5).
    `tecctl control -c autotuned-pid --gains FILE` uses them."""
    from tecctl import api

    with error_edge():
        spec = api.driver(driver, module=module, preset=preset, realtime=realtime,
                          polarity=polarity, current_limit=current_limit, tc_min=tc_min,
                          tc_max=tc_max, port=port, address=address, baud=baud,
                          interface=interface, channel=channel, timeout=timeout)
        show = not json_out and err_console.is_terminal
        with _tune_progress(show, search_evals if search else 0) as (phases, progress):
            done = api.tune(spec, out, method=method, rule=rule, from_log=from_log,
                            setpoint=setpoint, check_step=check_step, check_tries=check_tries,
                            detune=detune, relay_a=relay_a, hysteresis_mk=hysteresis_mk,
                            preroll=preroll, search=search, search_evals=search_evals,
                            seed=seed, force=force, check=not no_check, station=station,
                            lot=lot, record=db if db is not None else api.DEFAULT_RECORD,
                            progress=progress, phase_progress=phases,
                            say=lambda line: err_console.print(line, highlight=False),
                            period=period)
        res, rule = done.result, done.result.rule
        if json_out:
            print_json(done.to_dict(), command="tune")
        else:
            f = res.fopdt
            ver = res.verification
            assert ver is not None and ver.passing is not None  # verify_gains raises otherwise
            m = ver.passing.metrics
            src = f"sweep {from_log}" if from_log is not None else f"{method} test"
            order = f"SOPDT T2={f.tau2_s:.3g} s, " if f.tau2_s > 0 else ""
            out_console.print(
                f"{src} on {driver} {module or ''}: K={f.gain_k_per_a:.3g} K/A, "
                f"T={f.tau_s:.3g} s, {order}L={1e3 * f.delay_s:.3g} ms -> {rule}: "
                f"Kp={res.kp:.4g} A/K, Ki={res.ki:.4g} A/(K·s), Kd={res.kd:.4g} A·s/K, "
                f"b={res.setpoint_weight:g}, Tf={1e3 * res.derivative_tau_s:.3g} ms")
            out_console.print(
                f"checked on {driver}: ±{check_step:g} K step settles in "
                f"{m['settling_worst_s']:.2f} s, overshoot {m['overshoot_mk']:.1f} mK, "
                f"p-p {m['tail_pp_mk']:.1f} mK (try {len(ver.tries)}, detune "
                f"×{ver.passing.detune:.3g}); wrote {out}")
            found = res.searched
            if found is not None and found.verification is not None:
                sm = found.verification.tries[-1].metrics
                out_console.print(
                    f"searched-pid ({found.test['search']['evals']} closed-loop trials): "
                    f"Kp={found.kp:.4g}, Ki={found.ki:.4g}, Kd={found.kd:.4g}, "
                    f"b={found.setpoint_weight:.2f}, Tr={found.prefilter_s:.3g} s; its check "
                    f"settles in {sm['settling_worst_s']:.2f} s worst, overshoot "
                    f"{sm['overshoot_mk']:.1f} mK")
            elif search:
                err_console.print("warning: the closed-loop gain search found no candidate "
                                  "that passed its check; the file holds the rule's gains only "
                                  "(`-c auto` runs autotuned-pid)")


SearchFn = Callable[[int, int, float], None]


@contextmanager
def _tune_progress(show: bool, search_evals: int
                   ) -> Iterator[tuple[Callable[..., None] | None, SearchFn | None]]:
    """Progress on stderr (:func:`step_bars`), one row per phase (pre-roll, relay or step test,
    each closed-loop check) and one for the gain search's trials; none with --json or off a
    terminal."""
    with step_bars(show) as phase:
        if phase is None or not search_evals:
            yield phase, None
            return

        def trials(done: int, _total: int, best: float) -> None:
            phase("closed-loop gain search", done / search_evals,
                  f"gain search (best {best:.2f})")

        yield phase, trials
