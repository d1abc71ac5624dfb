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
    DriverOpt,
    InterfaceOpt,
    JsonOpt,
    ModuleOpt,
    NoCheckOpt,
    PolarityOpt,
    PortOpt,
    PresetOpt,
    RealtimeOpt,
    TcMaxOpt,
    TcMinOpt,
    TimeoutOpt,
    build_driver,
    err_console,
    error_edge,
    make_limits,
    out_console,
    print_json,
)
from tecctl.inputs import MAX_DURATION_S, TEMP_RANGE, option_check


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
) -> None:
    """Identify the module (relay or step test through the driver, or --from-log a sweep), derive
    PID gains by a documented rule (AMIGO or SIMC), and check them with a closed-loop step on the
    same driver, detuning until the loop settles into ±10 mK with small overshoot and no
    sustained oscillation; only gains that passed are written (else exit 5).
    `tecctl control -c autotuned-pid --gains FILE` uses them."""
    from tecctl.control.autotune import METHODS, RULES
    from tecctl.control.tunepipe import tune_verified
    from tecctl.driver import get_driver_class
    from tecctl.errors import ConfigError

    with error_edge():
        if method not in METHODS:
            raise ConfigError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
        rule = rule or ("simc" if from_log is not None else "amigo")
        if rule not in RULES:
            raise ConfigError(f"--rule {rule!r}: choose one of {', '.join(RULES)}")
        if check_tries < 1 or not 0.0 < detune < 1.0 or not check_step != 0.0:
            raise ConfigError("--check-tries must be >= 1, --detune in (0, 1) and --check-step "
                              "non-zero")
        if search and search_evals < 2:
            raise ConfigError("--search-evals must be >= 2 (or pass --no-search)")
        if out.exists() and not force:
            raise ConfigError(f"{out} exists; pass --force to overwrite it")
        model = stats = None
        if from_log is not None:
            from tecctl.control.fromlog import identify_from_log

            model, stats = identify_from_log(from_log, setpoint)
        limits = make_limits(current_limit, tc_min, tc_max)
        if not tc_min < setpoint < tc_max:
            raise ConfigError(f"--setpoint {setpoint:g} °C is outside the Tc safety window "
                              f"({tc_min:g} .. {tc_max:g} °C)")
        cls = get_driver_class(driver)
        drv = build_driver(cls, limits, preset=preset, module=module, seed=seed,
                           realtime=realtime, polarity=polarity, port=port, address=address, baud=baud,
                           interface=interface, channel=channel, timeout=timeout)
        test_opts: dict[str, float] = {"preroll_s": preroll}
        if method == "relay":
            test_opts.update(relay_a=relay_a, hysteresis_k=1e-3 * hysteresis_mk)
        with drv, _search_progress(search and not json_out, search_evals) as progress:
            from tecctl.commands.check import check_board

            check_board(drv, skip=no_check)
            # the module is driven from here on (minutes on a board): say so before it starts
            what = "the closed-loop check" if from_log is not None else f"the {method} test"
            err_console.print(f"[dim]tune: {what} on {driver} at {setpoint:g} °C (the output "
                              f"is on until it ends)[/]", highlight=False)
            res = tune_verified(drv, method, rule, setpoint, test_opts, model=model,
                                model_stats=stats, limit_a=float(limits.current_a),
                                check_step=check_step, check_tries=check_tries, detune=detune,
                                search=search, search_evals=search_evals, progress=progress)
        res.test["module"] = module
        out.parent.mkdir(parents=True, exist_ok=True)
        res.save(out)
        if json_out:
            print_json({"out": str(out), **res.to_dict()})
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


@contextmanager
def _search_progress(show: bool, total: int) -> Iterator[Callable[[int, int, float], None] | None]:
    """A progress bar on stderr for the search's trials (none with --json or --no-search)."""
    if not show:
        yield None
        return
    from rich.progress import Progress

    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("closed-loop gain search", total=total)

        def update(done: int, _total: int, best: float) -> None:
            bar.update(task, completed=done, description=f"gain search (best {best:.2f})")

        yield update
