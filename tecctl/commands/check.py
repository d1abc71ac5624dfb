"""``tecctl check``: commission a board before anything drives its module — sensor (rate, noise,
plausibility), current readback and the polarity from a small bounded pulse
(:mod:`tecctl.commission`). ``excite``, ``tune`` and ``control`` run the same check first on a
board (:func:`check_board`). A failed check exits 9 with one line naming the fix."""

from __future__ import annotations

from typing import Any

from tecctl.commands.common import (
    TC_MAX_DEFAULT,
    AddressOpt,
    BaudOpt,
    ChannelOpt,
    CurrentLimitOpt,
    DriverOpt,
    InterfaceOpt,
    JsonOpt,
    ModuleOpt,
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
from tecctl.station import StationFileOpt


def check(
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
    current_limit: CurrentLimitOpt = 1.5,
    tc_min: TcMinOpt = -5.0,
    tc_max: TcMaxOpt = TC_MAX_DEFAULT,
    json_out: JsonOpt = False,
    station_file: StationFileOpt = None,
) -> None:
    """Commission a board: sensor reading rate, noise and plausibility (output off), current
    readback, and the module's polarity from a ±0.3 A pulse of at most 1 s, stopped as soon as
    its sign is clear. Exit 0 when every check passes, 9 when one fails (with the fix)."""
    from tecctl.commission import commission
    from tecctl.driver import get_driver_class
    from tecctl.errors import CommissioningFailed

    with error_edge():
        limits = make_limits(current_limit, tc_min, tc_max)
        cls = get_driver_class(driver)
        drv = build_driver(cls, limits, preset=preset, module=module, seed=0, realtime=realtime,
                           polarity=polarity, port=port, address=address, baud=baud,
                           interface=interface, channel=channel, timeout=timeout)
        with drv:
            res = commission(drv)
        if json_out:
            print_json(res.to_dict(), command="check")
        else:
            out_console.print(result_table(res))
        if not res.ok:
            raise CommissioningFailed(f"check failed: {res.failure()}", res)


def result_table(res: Any) -> Any:
    from rich.table import Table

    t = Table(title=f"tecctl check: {res.driver} (polarity {res.configured_polarity}) — "
                    f"{'PASS' if res.ok else 'FAIL'}")
    for col in ("check", "result", "value", "detail"):
        t.add_column(col, overflow="fold")  # folded, never cut with "…" at 80 columns
    for item in res.items:
        t.add_row(item.name, "ok" if item.ok else "FAIL", item.value, item.detail)
    t.caption = (f"{res.duration_s:.2f} s, cold side moved at most {1e3 * res.excursion_k:.0f} mK"
                 + (f"; fix: {res.fix}" if res.fix else ""))
    return t


def check_board(drv: Any, skip: bool = False) -> Any:
    """The commissioning check a command runs on an *open* board driver before it drives the
    module (:func:`tecctl.api.check_board`), its line on stderr: nothing on the simulator or
    with ``--no-check``; :class:`~tecctl.errors.CommissioningFailed` (exit 9, the fix in its
    line) when it fails."""
    from tecctl.api import check_board as check

    return check(drv, skip=skip, say=lambda line: err_console.print(line, highlight=False))
