"""``tecctl ports``: the serial ports this machine has (pyserial's listing), and with ``--scan
PORT`` the MeCom addresses that answer on one of them — what a station file's ``port`` and
``address`` should say."""

from __future__ import annotations

from typing import Annotated

import typer

from tecctl.commands.common import (
    BaudOpt,
    JsonOpt,
    err_console,
    error_edge,
    out_console,
    print_json,
    step_bars,
)
from tecctl.inputs import option_check


def ports(
    scan: Annotated[str | None, typer.Option(
        "--scan", metavar="PORT", callback=option_check("--scan"),
        help="Ask MeCom addresses 0..--max-address on this port (a device or a pyserial URL) "
             "for their identification.")] = None,
    max_address: Annotated[int, typer.Option(
        callback=option_check("--max-address", ge=0, le=254),
        help="Highest MeCom address --scan asks (254 at most; 255 is broadcast).")] = 15,
    timeout: Annotated[float, typer.Option(
        callback=option_check("--timeout", gt=0, le=10),
        help="Seconds to wait for each address's reply.")] = 0.05,
    baud: BaudOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """List the serial ports (device, description, hardware id); with --scan PORT, the MeCom
    boards answering on it. Exit 0 also when none is found; 3 when the port does not open."""
    with error_edge():
        if scan is not None:
            from tecctl_drivers.mecom_scan import scan_mecom

            with step_bars(not json_out and err_console.is_terminal) as progress:
                hits = scan_mecom(scan, range(max_address + 1), timeout=timeout,
                                  baud=baud or 57600, progress=progress)
            if json_out:
                print_json({"port": scan, "addresses": f"0-{max_address}",
                            "found": [{"address": h.address, "identification": h.identification}
                                      for h in hits]}, command="ports scan")
                return
            if not hits:
                out_console.print(f"no MeCom board answers on {scan} at addresses "
                                  f"0-{max_address}", highlight=False)
            for h in hits:
                out_console.print(f"{scan}  address {h.address}  {h.identification}",
                                  highlight=False, markup=False)
            return
        from serial.tools import list_ports

        found = sorted(list_ports.comports(), key=lambda p: p.device)
        rows = [{"device": p.device, "description": p.description, "hwid": p.hwid}
                for p in found]
        if json_out:
            print_json({"ports": rows}, command="ports")
            return
        if not rows:
            out_console.print("no serial ports found (a socket:// URL still works as --port)")
        for r in rows:
            out_console.print(f"{r['device']}  {r['description']}  [{r['hwid']}]",
                              highlight=False, markup=False)
