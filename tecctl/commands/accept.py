"""``tecctl accept``: judge one module against an acceptance spec: the physical checks from its
sweep log, the fit checks from its model directory, the closed loop on the module itself."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from tecctl.commands.common import (
    SEED,
    TC_MAX_DEFAULT,
    AddressOpt,
    BaudOpt,
    ChannelOpt,
    CurrentLimitOpt,
    InterfaceOpt,
    JsonOpt,
    ModuleOpt,
    NoCheckOpt,
    PolarityOpt,
    PortOpt,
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
    step_bars,
)
from tecctl.errors import ConfigError
from tecctl.station import StationFileOpt


def accept(
    log: Annotated[Path, typer.Argument(help="The module's sweep log (from `tecctl excite`).",
                                        metavar="LOG")],
    model: Annotated[Path | None, typer.Option(
        help="The module's model directory from `tecctl fit` (its validation R², grey-box model "
             "and the controller's surrogate); without it the fit checks cannot pass "
             "(model-unidentified).")] = None,
    spec: Annotated[str | None, typer.Option(
        "--accept", help="Acceptance spec: a TOML path or a built-in name (default 'default'; "
                         "per family: paper, butterfly, four-node, …).",
        envvar="TECCTL_ACCEPT")] = None,
    driver: Annotated[str | None, typer.Option(
        "--driver", "-d", help="Run the spec's closed loop on the module through this driver "
                               "(see `tecctl drivers`); without it, on the validated grey-box "
                               "model's plant, never on an unvalidated twin.")] = None,
    module: ModuleOpt = None,
    preset: Annotated[str | None, typer.Option(
        help="sim: the plant family; default the log's.")] = None,
    defect: Annotated[str | None, typer.Option(
        help="sim: a deliberately broken module (tecctl.plant.defects); default the log's.")
                      ] = None,
    seed: Annotated[int, typer.Option(callback=SEED,
        help="Sensor-noise seed on sim.")] = 0,
    realtime: RealtimeOpt = False,
    port: PortOpt = None,
    address: AddressOpt = None,
    baud: BaudOpt = None,
    interface: InterfaceOpt = None,
    channel: ChannelOpt = None,
    timeout: TimeoutOpt = None,
    current_limit: CurrentLimitOpt = 1.5,
    tc_min: TcMinOpt = -5.0,
    tc_max: TcMaxOpt = TC_MAX_DEFAULT,
    polarity: PolarityOpt = "normal",
    no_check: NoCheckOpt = False,
    plot: Annotated[Path | None, typer.Option(help="Write the closed-loop run's plot (PNG).")
                    ] = None,
    json_out: JsonOpt = False,
    station_file: StationFileOpt = None,
) -> None:
    """Accept or reject one module against an acceptance spec.

    Exit 0 pass, 6 rejected (a physical or closed-loop check failed), 7 model unidentified (no
    validated model; the module may be fine), 8 unchecked (no check could run).

    The physical checks (TEC resistance, Seebeck coefficient, sensor offset, sink and object
    responses) come from the sweep alone, whatever the fit identified; the fit checks from
    --model; the closed loop runs on --driver (the module itself), or else on the validated
    grey-box model. On a board the commissioning check (`tecctl check`: sensor, current
    readback, polarity) runs first, as before every command that drives a module (exit 9).
    """
    with error_edge():
        from tecctl.acceptance import evaluate, load_spec, stored_fit_summary
        from tecctl.errors import VERDICT_EXIT
        from tecctl.log import load_log

        if spec is not None and spec.lower() == "none":
            raise ConfigError("--accept none: `tecctl accept` needs a spec to judge by")
        acceptance_spec = load_spec(spec)
        sweep = load_log(log)
        serial = sweep.meta.get("module")
        if module is not None and serial is not None and module != serial:
            raise ConfigError(f"{log} is a sweep of module {serial}, --module says {module}")
        serial = serial or module
        summary: dict[str, Any] = {}
        if model is not None:
            summary = stored_fit_summary(model)
            others = {m["module"] for m in summary["models"].values()} - {None, serial}
            if others:
                raise ConfigError(f"{model} is a model of module {', '.join(sorted(others))}, "
                                  f"{log} a sweep of {serial}")
        target = None
        if driver is not None:
            from tecctl.driver import get_driver_class

            cls = get_driver_class(driver)  # an unknown one is an error, needed or not
        if driver is not None and acceptance_spec.closed_loop is None:
            err_console.print(f"warning: spec {acceptance_spec.name} has no closed loop: "
                              f"--driver {driver} is not used", highlight=False, markup=False)
        elif driver is not None:
            # on sim, by default the very module the log swept (its family, serial and defect)
            def make_target() -> Any:
                return build_driver(
                    cls, make_limits(current_limit, tc_min, tc_max),
                    preset=preset or sweep.meta.get("preset") or "paper", module=serial,
                    seed=seed, realtime=realtime, polarity=polarity, port=port,
                    address=address, baud=baud, interface=interface, channel=channel,
                    timeout=timeout, defect=defect if defect is not None else (
                        sweep.meta.get("defect") if cls.simulated else None))

            if not cls.simulated and not no_check:
                # before the closed loop drives it: a reversed or dead board stops here (exit 9)
                from tecctl.commands.check import check_board

                with make_target() as board:
                    check_board(board)
            target = make_target()
        elif defect is not None or preset is not None:
            raise ConfigError("--preset and --defect pick the simulated module of --driver sim")
        # the closed loop takes seconds (a minute on a board): its progress on a terminal
        with step_bars(not json_out and err_console.is_terminal) as progress:
            entry = evaluate(acceptance_spec, summary, model, serial, sweep.meta.get("preset"),
                             plot, sweep=sweep, driver=target, progress=progress)
        code = VERDICT_EXIT.get(entry["verdict"], 1)
        if json_out:
            print_json({"log": str(log), "model": None if model is None else str(model),
                        "driver": driver, "module": serial, "acceptance": entry}, command="accept")
        else:
            from tecctl.commands.fit import verdict_line

            out_console.print(checks_table(entry))
            out_console.print(verdict_line(entry, None))
        if code:
            raise typer.Exit(code)


def checks_table(entry: dict[str, Any]) -> Any:
    """The acceptance entry's checks: name, value, limit, status and why."""
    from rich import box
    from rich.table import Table

    t = Table(title=f"acceptance: spec {entry['spec']['name']} ({entry['spec']['source']})",
              box=box.SIMPLE_HEAD)
    t.add_column("check", no_wrap=True)
    t.add_column("value", justify="right", no_wrap=True)
    t.add_column("limit", overflow="fold")
    t.add_column("status", no_wrap=True)
    t.add_column("why", min_width=16, overflow="fold")
    for c in entry["checks"]:
        lim = c["limit"]
        if c["op"] == "in":
            lo, hi = lim
            limit = f"[{'-inf' if lo is None else f'{lo:.4g}'}, " \
                    f"{'inf' if hi is None else f'{hi:.4g}'}]"
        else:
            limit = f"{c['op']} {lim}"
        value = "—" if c["value"] is None else f"{c['value']:.4g}"
        colour = {"pass": "green", "fail": "red"}.get(c["status"], "yellow")
        why = "" if c["status"] == "pass" else c["detail"] or ""
        if c["status"] == "fail" and c["op"] == "in" and c["value"] is not None:
            why = "below" if lim[0] is not None and c["value"] < lim[0] else \
                "above"
        t.add_row(c["check"], value, limit, f"[{colour}]{c['status']}[/]", why)
    return t
