"""Which MeCom addresses answer on a port (``tecctl ports --scan PORT``).

One link is opened; each address in turn is asked for its identification (``?IF``) once, with a
short timeout and no retry, so a scan of 0..N costs at most (N + 1) x timeout where nothing
answers. Nothing is written to a board: ``?IF`` only reads.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from tecctl.errors import DeviceError, DriverOperationError, DriverTimeout
from tecctl_drivers.mecom import MeComDriver


@dataclass
class ScanHit:
    address: int
    identification: str


def scan_mecom(port: str, addresses: Iterable[int], *, timeout: float = 0.05,
               baud: int = 57600,
               progress: Callable[[str, float], None] | None = None) -> list[ScanHit]:
    """The addresses on ``port`` that answer ``?IF``, with what they answer. A port that does not
    open is :class:`~tecctl.errors.DriverNotAvailable` (one line, exit 3). ``progress(step,
    fraction)`` after each address asked (a scan of 255 silent addresses takes 255 timeouts)."""
    addresses = list(addresses)
    link = MeComDriver(port=port, baud=baud, timeout=timeout, retries=0)
    link._open_link(baud, timeout, "MeCom port")
    hits = []
    try:
        for i, address in enumerate(addresses):
            if progress is not None:
                progress(f"scanning {port}, {len(addresses)} addresses", i / len(addresses))
            link.address = address
            try:
                ident = link._request("?IF", "ident")
            except (DriverTimeout, DeviceError):
                continue  # nobody there, or a board that refuses ?IF: not a MeCom board to use
            except DriverOperationError:  # a garbled reply: no board to use at this address
                if link._link_lost is not None:  # the port itself went away: say so
                    raise
                continue
            hits.append(ScanHit(address, ident.rstrip()))
    finally:
        link._release()
    return hits
