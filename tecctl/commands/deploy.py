"""``tecctl deploy``: write a module's verified gains into its board's own temperature loop,
verify that loop with a closed-loop step read back from the board, and only then (on request)
leave it running and save it to flash (:mod:`tecctl.deploy`). The calibration record keeps what
was written and how the verify went."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from tecctl.commands.common import (
    TC_MAX_DEFAULT,
    AddressOpt,
    BaudOpt,
    ChannelOpt,
    CurrentLimitOpt,
    DbOpt,
    DriverOpt,
    InterfaceOpt,
    JsonOpt,
    ModuleOpt,
    NoCheckOpt,
    PolarityOpt,
    PortOpt,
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
    step_bars,
)
from tecctl.inputs import MAX_DURATION_S, TEMP_RANGE, option_check


def deploy(
    gains: Annotated[Path, typer.Option(help="Gains file from `tecctl tune` (its closed-loop "
                                             "check must have passed).")],
    gains_from: Annotated[str, typer.Option(
        help="rule: the tuning rule's gains (as `tune` checked them); searched: the closed-loop "
             "search's. The board takes plain Kp/Ti/Td: a setpoint weight, its prefilter and a "
             "schedule are dropped (said so).")] = "rule",
    target: Annotated[float | None, typer.Option(
        callback=option_check("--target", ge=TEMP_RANGE[0], le=TEMP_RANGE[1]),
        help="The board's target temperature (°C); default the tuning's setpoint.")] = None,
    step: Annotated[float, typer.Option(
        callback=option_check("--step", ge=-20, le=20),
        help="The verify step (K): target -> target + step -> target on the board's loop.")
                    ] = 2.0,
    hold: Annotated[float, typer.Option(
        callback=option_check("--hold", gt=0, le=MAX_DURATION_S),
        help="Seconds the verify holds each setpoint.")] = 20.0,
    preroll: Annotated[float, typer.Option(
        callback=option_check("--preroll", ge=0, le=MAX_DURATION_S),
        help="Seconds the board's loop holds the target before the verify step.")] = 30.0,
    max_overshoot_mk: Annotated[float | None, typer.Option(
        callback=option_check("--max-overshoot-mk", gt=0, le=1e5),
        help="Verify criterion: largest overshoot (mK); default 5 % of the step.")] = None,
    max_settling_s: Annotated[float | None, typer.Option(
        callback=option_check("--max-settling-s", gt=0, le=MAX_DURATION_S),
        help="Verify criterion: settling into ±10 mK (s); default half of --hold.")] = None,
    ramp: Annotated[float | None, typer.Option(
        callback=option_check("--ramp", gt=0, le=1000),
        help="The board's setpoint ramp (K/s), tried alone; default: the rate whose ramp lags "
             "the verify step as much as the dropped prefilter, slowed after an overshoot.")
                    ] = None,
    board_search: Annotated[bool, typer.Option(
        "--board-search/--no-board-search",
        help="Search the gains for the board's own loop (Kp, Ti, Td in x1.25 steps around the "
             "file's, then the ramp ladder), each trial a verify step on the board, keeping "
             "the fastest that passes; --no-board-search: the file's gains, ramp ladder only.")
                      ] = True,
    board_evals: Annotated[int, typer.Option(
        callback=option_check("--board-evals", ge=1, le=50),
        help="At most this many verify steps on the board in all; each takes --preroll + 1 + "
             "2 x --hold seconds of board time (71 s at the defaults).")] = 10,
    voltage_limit: Annotated[float | None, typer.Option(
        callback=option_check("--voltage-limit", gt=0, le=100),
        help="Write this Voltage Limitation (V) too; default: leave the board's.")] = None,
    flash: Annotated[bool, typer.Option(
        "--flash", help="After a passing verify, save the configuration to the board's flash "
                        "(wears it; without this nothing is saved).")] = False,
    leave_running: Annotated[bool, typer.Option(
        "--leave-running", help="After a passing verify, leave the board's own loop holding "
                                "the target (default: its output off).")] = False,
    driver: DriverOpt = "mecom",
    module: ModuleOpt = None,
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
    db: DbOpt = None,
    station: StationOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Deploy verified gains into the board's own temperature controller: write them (Kp A/K,
    Ti = Kp/Ki s, Td = Kd/Kp s), the target and the limits, read them back, switch the board to
    its own loop and verify it with a step (the `tune` check's criteria). Passing: the output
    goes off (or --leave-running keeps the loop on) and --flash saves it. Failing: output off,
    the board's previous settings back, nothing saved, exit 5."""
    from tecctl.control.tuning import TuneResult
    from tecctl.db import open_db
    from tecctl.deploy import deploy_criteria, deploy_to_board, plan_deploy
    from tecctl.driver import get_driver_class, on_board_loop
    from tecctl.errors import ConfigError, VerificationFailed

    with error_edge():
        limits = make_limits(current_limit, tc_min, tc_max)
        cls = get_driver_class(driver)
        on_board_loop(cls)  # sim, ascii, can: one line, before anything is opened
        if polarity != "normal":
            raise ConfigError("--polarity reversed: the board's own loop cannot flip its sign; "
                              "swap the module's leads and commission it again")
        tuning = TuneResult.load(gains)
        r = float(tuning.test.get("setpoint_c", 25.0)) if target is None else target
        for what, value in (("--target", r), ("--target + --step", r + step)):
            if not tc_min < value < tc_max:
                raise ConfigError(f"{what} {value:g} °C is outside the Tc safety window "
                                  f"({tc_min:g} .. {tc_max:g} °C)")
        if step == 0:
            raise ConfigError("--step must be non-zero (the verify is a step)")
        plan = plan_deploy(tuning, gains_from, r, voltage_limit, step_k=step, ramp_k_per_s=ramp)
        if plan.settings.current_limit_a > limits.current_a:
            raise ConfigError(f"the gains were checked at {plan.settings.current_limit_a:g} A, "
                              f"above --current-limit {limits.current_a:g} A: re-tune at this "
                              "limit or raise it")
        criteria = deploy_criteria(step, hold, max_overshoot_mk, max_settling_s)
        record = open_db(db)  # fail fast on an unreadable record, before the board is touched
        drv = build_driver(cls, limits, preset=None, module=module, seed=None, realtime=False,
                           port=port, address=address, baud=baud, interface=interface,
                           channel=channel, timeout=timeout)
        from tecctl.db import now_iso

        started = now_iso()
        with drv:
            from tecctl.commands.check import check_board

            check_board(drv, skip=no_check)
            for line in plan.dropped:
                err_console.print(f"[dim]deploy: dropped {line}[/]", highlight=False)
            err_console.print(f"[dim]deploy: the board's own loop on {driver} holds "
                              f"{r:g} °C, then a {step:+g} K step and back ({hold:g} s each; "
                              "the output is on until it ends)[/]", highlight=False)
            per_trial = preroll + 1.0 + 2.0 * hold
            err_console.print(f"[dim]deploy: up to {board_evals} verify steps on the board, "
                              f"{per_trial:g} s each (at most {board_evals * per_trial / 60:.3g} "
                              f"min){'' if board_search else '; no board search'}[/]",
                              highlight=False)
            with step_bars(not json_out and err_console.is_terminal) as progress:
                res = deploy_to_board(drv, plan, step_k=step, hold_s=hold, preroll_s=preroll,
                                      criteria=criteria, flash=flash,
                                      leave_running=leave_running, search_ramp=ramp is None,
                                      board_search=board_search, board_evals=board_evals,
                                      progress=progress)
            board = drv.describe()
            if res.left_running:
                drv.release_running()  # the one way out that leaves the output on
        _record(record, res, module, station, board, gains, started)
        if res.exception is not None:  # recorded: now the one error line and its exit code
            if not res.restored:
                err_console.print("[yellow]warning: the board's previous settings could not "
                                  "be written back; its own loop may still run: check it[/]")
            raise res.exception
        _report(res, driver, json_out)
        if not res.passed:
            raise VerificationFailed(
                f"the board's own loop failed its verify ({'; '.join(res.failures)}); output "
                "off, the board's previous settings written back, nothing saved to flash")


def _record(record: Any, res: Any, module: str | None, station: str | None,
            board: dict[str, Any], gains: Path, started: str) -> None:
    if record is None:
        return
    import hashlib

    from tecctl.db import record_deployment
    from tecctl.errors import DatabaseError

    try:
        record_deployment(record, serial=module, station=station, board=board,
                          gains_path=gains,
                          gains_sha256=hashlib.sha256(gains.read_bytes()).hexdigest(),
                          written=res.written, read_back=res.read_back,
                          verify=res.verify_dict(), passed=res.passed, flashed=res.flashed,
                          left_running=res.left_running,
                          status=res.status,
                          error=res.error if res.error is not None
                          else None if res.passed else "; ".join(res.failures),
                          started_at=started)
    except (DatabaseError, OSError) as exc:
        err_console.print(f"[yellow]warning: deployment not recorded in the calibration "
                          f"record: {exc}[/]")
    finally:
        record.close()


def _report(res: Any, driver: str, json_out: bool) -> None:
    m = res.metrics
    if json_out:
        print_json({"driver": driver, "written": res.written, "read_back": res.read_back,
                    **res.verify_dict(), "flashed": res.flashed,
                    "left_running": res.left_running}, command="deploy")
        return
    s = res.plan.settings
    out_console.print(f"wrote to {driver}: target {s.target_c:g} °C, Kp={s.kp_a_per_k:.4g} A/K, "
                      f"Ti={s.ti_s:.4g} s, Td={s.td_s:.4g} s, current limit "
                      f"{s.current_limit_a:g} A ({res.plan.source} gains); read back "
                      f"{'ok' if m.get('read_back_ok') else 'WRONG'}")
    out_console.print(f"gains: {res.plan.gain_rule}; setpoint ramp: {res.plan.ramp_rule}",
                      highlight=False)
    chosen = res.search.get("chosen")
    for k, tried in enumerate(res.tries):
        ramp = tried["ramp_k_per_s"]
        verdict = ("pass, settles in " f"{tried['metrics']['settling_worst_s']:.2f} s"
                   if tried["passed"] else "; ".join(tried["failures"]))
        out_console.print(f"  trial {k + 1}: Kp={tried['kp_a_per_k']:.4g} Ti={tried['ti_s']:.4g} "
                          f"Td={tried['td_s']:.4g}"
                          f"{'' if ramp is None else f' ramp {ramp:.4g} K/s'}: {verdict}"
                          f"{'  <- kept' if k == chosen and res.passed else ''}",
                          highlight=False)
    if "settling_each_s" in m:
        each = ", ".join(f"{v:.2f}" for v in m["settling_each_s"])
        over = ", ".join(f"{v:.1f}" for v in m["overshoot_each_mk"])
        out_console.print(f"verify on the board's loop: {res.step_k:+g} K step and back settle "
                          f"in {each} s (±10 mK), overshoot {over} mK -> "
                          f"{'PASS' if res.passed else 'FAIL'}")
    if res.passed:
        end = "left running at the target" if res.left_running else "output off"
        saved = "saved to flash" if res.flashed else "not saved to flash (--flash saves it)"
        out_console.print(f"board: {end}; {saved}")
