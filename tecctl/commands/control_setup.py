"""The command layer's side of a ``tecctl control`` run: the metrics table it prints, and the
run's setup (:mod:`tecctl.control.runsetup`: resources, tuning on the run's driver) with its
lines on stderr, for the benchmarks and tests that call it directly."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from rich.table import Table

from tecctl.commands.common import err_console

#: the metrics table's short headers (it fits 80 columns) and the legend printed under it
SHORT_HEADERS = {
    "ss_error_mk": "SS", "settling_s": "t±10", "settling_2pct_s": "t2%", "rmse_mk": "RMSE",
    "stability_mk": "p-p", "overshoot_mk": "OS", "peak_dev_mk": "peak", "recovery_s": "rec",
    "compute_p50_ms": "cpu",
}
LEGEND = {
    "ss_error_mk": "SS steady-state error", "rmse_mk": "RMSE", "stability_mk": "p-p stability",
    "overshoot_mk": "OS overshoot", "peak_dev_mk": "peak disturbance deviation",
    "settling_s": "t±10 settling into ±10 mK", "settling_2pct_s": "t2% into 2 % of the step",
    "recovery_s": "rec recovery", "compute_p50_ms": "cpu compute per cycle, median",
}
_UNITS = (("mK", ("ss_error_mk", "rmse_mk", "stability_mk", "overshoot_mk", "peak_dev_mk")),
          ("s", ("settling_s", "settling_2pct_s", "recovery_s")), ("ms", ("compute_p50_ms",)))


def _fmt(v: Any) -> str:
    """A metric in at most 6 characters: two decimals, one from 100, none from 1000."""
    if isinstance(v, float):
        if math.isnan(v):
            return "n/a"
        return f"{v:.2f}" if abs(v) < 100 else f"{v:.1f}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def metrics_table(title: str, rows: dict[str, dict[str, Any]]) -> Table:
    """One row per controller, the metrics any row has, in short headers (80 columns hold
    nine) with the legend as its caption; a --compare row that could not run says why."""
    from rich import box

    present = [k for k in SHORT_HEADERS if any(k in r for r in rows.values())]
    legend = "; ".join(
        f"{unit}: {', '.join(LEGEND[k] for k in keys if k in present)}"
        for unit, keys in _UNITS if any(k in present for k in keys))
    t = Table(title=title, caption=legend, caption_justify="left", box=box.SIMPLE_HEAD,
              pad_edge=False, collapse_padding=True)
    t.add_column("controller", overflow="fold")
    # a --compare row that could not run says why instead of its metrics
    failures = any(r.get("status", "ok") != "ok" for r in rows.values())
    if failures:
        t.add_column("status", overflow="fold")
    for k in present:
        t.add_column(SHORT_HEADERS[k], justify="right", no_wrap=True)
    for name, r in rows.items():
        status = [f"failed: {r.get('reason', '')}" if r.get("status", "ok") != "ok" else "ok"]
        t.add_row(name, *(status if failures else []),
                  *(_fmt(r.get(k, float("nan"))) for k in present))
    return t


def estimator_json(resources: Any) -> dict[str, Any]:
    """The estimator settings of a run that used one (the ``--json`` "estimator" entry)."""
    if resources.greybox is None:
        return {}
    return {"estimator": resources.noise.kwargs()}


def check_model_needs(names: list[str], model: Path | None, estimator: str | None) -> None:
    """:func:`tecctl.control.runsetup.check_model_needs`."""
    from tecctl.control.runsetup import check_model_needs as check

    check(names, model, estimator)


def _say(line: str) -> None:
    err_console.print(line, highlight=False)


def controller_resources(names: list[str], model: Path | None, estimator: str | None,
                         meas_noise_mk: float, q_dist: float | None, q_boost: float | None,
                         gains: Path | None, simulated: bool, preset: str, module: str | None,
                         make_driver: Any, period_s: float = 0.01) -> Any:
    """:func:`tecctl.control.runsetup.controller_resources`, its lines on stderr."""
    from tecctl.control.runsetup import controller_resources as resources

    return resources(names, model, estimator, meas_noise_mk, q_dist, q_boost, gains, simulated,
                     preset, module, make_driver, say=_say, period_s=period_s)


def tune_on_driver(drv: Any, preset: str | None, module: str | None, method: str = "relay",
                   rule: str = "amigo", setpoint: float = 25.0, dt: float | None = None) -> Any:
    """:func:`tecctl.control.runsetup.tune_on_driver`, its lines on stderr."""
    from tecctl.control.runsetup import tune_on_driver as tune

    return tune(drv, preset, module, method, rule, setpoint, say=_say, dt=dt)
