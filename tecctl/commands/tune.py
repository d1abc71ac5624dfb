"""``tecctl tune``: auto-tune a PID on the module (relay or step test) and store the gains."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tecctl.commands.common import (
    AddressOpt,
    BaudOpt,
    ChannelOpt,
    CurrentLimitOpt,
    DriverOpt,
    InterfaceOpt,
    JsonOpt,
    ModuleOpt,
    PortOpt,
    PresetOpt,
    RealtimeOpt,
    TcMaxOpt,
    TcMinOpt,
    TimeoutOpt,
    build_driver,
    error_edge,
    make_limits,
    out_console,
    print_json,
)


def tune(
    out: Annotated[Path, typer.Option("--out", "-o", help="Gains file to write (JSON).")],
    method: Annotated[str, typer.Option(help="relay (Åström–Hägglund, with hysteresis) or step "
                                             "(open-loop step, FOPDT fit).")] = "relay",
    rule: Annotated[str, typer.Option(help="amigo (PID, setpoint weight) or simc (PI).")
                    ] = "amigo",
    setpoint: Annotated[float, typer.Option(help="Temperature (°C) the test runs at.")] = 25.0,
    relay_a: Annotated[float, typer.Option(help="Relay amplitude (A) around the bias.")] = 0.3,
    hysteresis_mk: Annotated[float, typer.Option(help="Relay hysteresis (mK); keep it above "
                                                      "~4x the sensor noise.")] = 10.0,
    preroll: Annotated[float, typer.Option(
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
    current_limit: CurrentLimitOpt = 1.5,
    tc_min: TcMinOpt = -5.0,
    tc_max: TcMaxOpt = 85.0,
    seed: Annotated[int, typer.Option(help="Sensor-noise seed on sim.")] = 0,
    force: Annotated[bool, typer.Option(help="Overwrite an existing gains file.")] = False,
    json_out: JsonOpt = False,
) -> None:
    """Identify the module by a relay or step test through the driver and derive PID gains by a
    documented rule (AMIGO or SIMC); `tecctl control -c autotuned-pid --gains FILE` uses them."""
    from tecctl.control.autotune import METHODS, autotune
    from tecctl.driver import get_driver_class
    from tecctl.errors import ConfigError

    with error_edge():
        if method not in METHODS:
            raise ConfigError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
        if out.exists() and not force:
            raise ConfigError(f"{out} exists; pass --force to overwrite it")
        limits = make_limits(current_limit, tc_min, tc_max)
        cls = get_driver_class(driver)
        drv = build_driver(cls, limits, preset=preset, module=module, seed=seed,
                           realtime=realtime, port=port, address=address, baud=baud,
                           interface=interface, channel=channel, timeout=timeout)
        test_opts: dict[str, float] = {"preroll_s": preroll}
        if method == "relay":
            test_opts.update(relay_a=relay_a, hysteresis_k=1e-3 * hysteresis_mk)
        with drv:
            res = autotune(drv, method, rule, setpoint, **test_opts)
            res.test["device"] = drv.describe()
        res.test["module"] = module
        out.parent.mkdir(parents=True, exist_ok=True)
        res.save(out)
        if json_out:
            print_json({"out": str(out), **res.to_dict()})
        else:
            f = res.fopdt
            out_console.print(
                f"{method} test on {driver} {module or ''}: FOPDT K={f.gain_k_per_a:.3g} K/A, "
                f"T={f.tau_s:.3g} s, L={1e3 * f.delay_s:.3g} ms -> {rule}: Kp={res.kp:.4g} A/K, "
                f"Ki={res.ki:.4g} A/(K·s), Kd={res.kd:.4g} A·s/K, b={res.setpoint_weight:g}, "
                f"Tf={1e3 * res.derivative_tau_s:.3g} ms; wrote {out}")
