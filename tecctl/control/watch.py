"""A closed-loop run's drift monitor and ``--adapt`` (:func:`tecctl.api.control`): which model the monitor
watches (``--model``, else the calibration record's standing fit of ``--module``), its baseline
(the record's, or this run's on a module that has none), the adaptation of the controller's
surrogate (resumed from the record's latest version), and what the record keeps afterwards
(every accepted update as a model version, the baseline, a "needs recalibration" alert).

What ``--adapt`` means per controller: the hybrids on a closed-form surrogate (``arxk+pid``,
``arxk+pid+pull``, ``arx…``, ``ridge…``) adapt that surrogate's linear part online
(:mod:`tecctl.estimate.adapt`); every other controller (the PID family, ``mpc``, the PINN/NN
hybrids) runs with the drift monitor only, and the run says so — the grey-box
re-identification of the MPC's model and a PINN fine-tune are not built yet.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def _stderr(line: str) -> None:
    from rich.console import Console

    Console(stderr=True).print(line, highlight=False, soft_wrap=True)


@dataclass
class Watch:
    """What watches one run: the monitor's model and baseline, the adaptation's state."""

    monitor_model: Any = None
    monitor_dir: Path | None = None
    monitor_sha: str | None = None
    baseline: Any = None
    adapt: bool = False
    model_sha: str | None = None  # the controller's --model artifact (the adapted model's base)
    resume: dict[str, Any] | None = None
    observers: dict[str, Any] = field(default_factory=dict)  # label -> Observed
    say: Callable[[str], None] = _stderr  # a line for the person at the terminal (rich markup)


def load_closed_form(model_dir: Path) -> Any:
    """The ``arxk`` (else ``arx``/``ridge``) model of a fit directory, or None."""
    import json

    from tecctl.errors import ConfigError
    from tecctl.surrogate.efficient import load_efficient
    from tecctl.surrogate.schema import EFFICIENT_VARIANTS

    for cand in (model_dir, *(model_dir / v for v in ("arxk", "arx", "ridge"))):
        meta = cand / "meta.json"
        if meta.is_file():
            try:
                doc = json.loads(meta.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(doc, dict) and doc.get("variant") in EFFICIENT_VARIANTS:
                try:
                    return load_efficient(cand)
                except ConfigError:  # the controller's own loading says what is wrong
                    return None
    return None


def prepare_watch(record: Any, module: str | None, model: Path | None, adapt: bool,
                  say: Callable[[str], None] = _stderr) -> Watch:
    """The monitor's model (``model``, else the record's standing fit of ``module``), its
    baseline from the record, and the version ``--adapt`` resumes from; the run's lines go to
    ``say``."""
    from tecctl.db import artifact_sha256
    from tecctl.estimate.drift import DriftBaseline

    w = Watch(adapt=adapt, say=say)
    mdir = model
    if mdir is None and record is not None and module is not None:
        fit = record.current_fit(module)
        if fit is not None and fit.get("model_path") and Path(fit["model_path"]).is_dir():
            mdir = Path(fit["model_path"])
    if mdir is not None:
        w.monitor_model = load_closed_form(mdir)
        if w.monitor_model is not None:
            w.monitor_dir, w.monitor_sha = mdir, artifact_sha256(mdir)
    if model is not None:
        w.model_sha = artifact_sha256(model)
    if record is not None and module is not None:
        if w.monitor_sha is not None:
            found = record.drift_baseline(module, w.monitor_sha)
            w.baseline = None if found is None else DriftBaseline.from_dict(found)
        if adapt and w.model_sha is not None:
            w.resume = record.latest_model_version(module, w.model_sha)
    if w.monitor_model is None and adapt:  # (said only when asked: other runs stay as they were)
        say("[dim]drift monitor: off (no closed-form model of the module: give "
            "--model, or --module with a fit in the calibration record)[/]")
    return w


def wrap(w: Watch, ctrl: Any, drv: Any, dt: float = 0.01) -> Any:
    """``ctrl`` with the drift monitor and (``--adapt``) the adaptation beside it."""
    from tecctl.control.adaptive import Observed, surrogate_of
    from tecctl.estimate.adapt import Adaptation, monitor_copy
    from tecctl.estimate.drift import DriftMonitor

    hours = (lambda: drv.operating_hours) if hasattr(drv, "operating_hours") else None
    monitor = None
    if w.monitor_model is not None:
        monitor = DriftMonitor(monitor_copy(w.monitor_model), dt, baseline=w.baseline,
                               hours=hours)
    adaptation = None
    if w.adapt:
        sur = surrogate_of(ctrl)
        if sur is None:
            w.say(f"[yellow]--adapt: {ctrl.name} has no closed-form surrogate to "
                  f"adapt; the drift monitor only[/]")
        else:
            import numpy as np

            version = 0
            if w.resume is not None and len(w.resume["coef"]) == len(sur.coef):
                sur.coef = np.asarray(w.resume["coef"], dtype=float)
                version = int(w.resume["version"])
            adaptation = Adaptation(sur, dt, hours=hours, version=version)
    if monitor is None and adaptation is None:
        return ctrl
    return Observed(ctrl, adaptation, monitor)


def finish_watch(w: Watch, record: Any, module: str | None, run_id: int | None,
                 rows: dict[str, dict[str, Any]] | None) -> bool:
    """With ``rows`` (the run's metrics, before it is recorded): put the observers' results into
    them; True when a drift alert stands at the end of the run. Without (after, with the run's
    id): record every accepted update as a model version, the alert, or this run's baseline on
    a module that had none."""
    if rows is not None:
        return _annotate(w, rows, module)
    if record is None or module is None:
        return False
    for label, obs in w.observers.items():
        mon, ad = obs.monitor, obs.adaptation
        if mon is not None and mon.alert is not None:
            record.raise_alert(module, {**mon.alert.to_dict(), "model_sha256": w.monitor_sha,
                                        "controller": label}, run_id)
        elif mon is not None and w.baseline is None and w.monitor_sha is not None:
            base = mon.finish()
            if base is not None:
                record.set_drift_baseline(module, w.monitor_sha, base.to_dict(), run_id)
                w.baseline = base
        if ad is not None and w.model_sha is not None:
            for up in ad.updates:
                change = {k: v for k, v in up.to_dict().items() if k != "coef_after"}
                record.add_model_version(module, w.model_sha, up.version, up.kind,
                                         up.coef_after, change, run_id)
    return False


def _annotate(w: Watch, rows: dict[str, dict[str, Any]], module: str | None) -> bool:
    import numpy as np

    alerted = False
    for label, obs in w.observers.items():
        row = rows.get(label)
        if row is None:
            continue
        cost = obs.observe_s
        if cost.size:
            row["observe_p50_ms"] = 1e3 * float(np.median(cost))
            row["observe_max_ms"] = 1e3 * float(cost.max())
        mon, ad = obs.monitor, obs.adaptation
        if mon is not None:
            summ = mon.summary()
            row["drift"] = {"alert": summ["alert"], "windows": len(summ["windows"]),
                            "baseline": "record" if w.baseline is not None else "none"}
            if mon.alert is not None:
                alerted = True
                w.say(f"[red]drift: {module or 'the module'} needs recalibration: "
                      f"{summ['alert']['reason']}[/]")
        if ad is not None:
            s = ad.summary()
            row["adaptation"] = {**s["counts"], "version": s["version"],
                                 "updates": [{k: u[k] for k in ("kind", "version", "t_s",
                                                                "validation")}
                                             for u in s["updates"]]}
    return alerted
