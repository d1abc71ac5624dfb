"""Batch fitting: many modules' sweeps fitted serially, in local worker processes, or on a Dask
distributed cluster — with the same results whichever way (a fit is a pure function of its log,
options and seed; every fit runs with one torch thread).

Roles:

* :func:`fit_one` runs on a worker: :func:`tecctl.fitting.fit_module` on one module's sweep into
  ``OUT/<serial>``, returned as a JSON-able dict with the fit's warnings (the worker prints
  nothing; the client shows them). It never raises for a bad sweep: a :class:`TecctlError` (or
  any exception) comes back as ``{"ok": False, "error": ...}``.
* :func:`run_batch` runs on the station (the client): skips a module whose standing model is
  current (the same sweep content and fit settings, :func:`~tecctl.record_policy.current_model`;
  ``refit`` fits it again), checks every other module before fitting
  (:mod:`tecctl.record_policy`: refit without ``--force``, a sweep changed since it was recorded;
  a non-empty output, a serial twice in one batch), dispatches (:mod:`tecctl.batch_executors`),
  and records each result in the calibration database as it arrives — only the client writes
  the database, so cluster workers need no access to it.
"""

from __future__ import annotations

import os
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tecctl.batch_executors import DIED, run_dask, run_pool
from tecctl.errors import ConfigError, TecctlError
from tecctl.fitting import FitOptions, fit_module, refuse_nonempty_out
from tecctl.record_policy import (
    current_model,
    fit_settings,
    module_lock,
    precheck_fit,
    record_fit,
    serial_of,
)

__all__ = ["DIED", "FitOptions", "FitTask", "ModuleResult", "fit_one", "run_batch"]


@dataclass(frozen=True)
class FitTask:
    log: str
    out: str
    serial: str
    options: FitOptions  # plots: the batch's root; this module's go to PLOTS/<serial>
    log_sha256: str = ""  # as checked by the client before dispatch

    def key(self) -> str:
        return f"tecctl-fit-{self.serial}"


@dataclass
class ModuleResult:
    serial: str
    log: str
    out: str | None
    ok: bool
    error: str | None = None
    verdict: str | None = None
    failed_checks: list[str] = field(default_factory=list)
    run_id: int | None = None
    elapsed_s: float | None = None
    worker: str | None = None
    summary: dict[str, Any] | None = None  # a FitSummary.to_dict()
    acceptance: dict[str, Any] | None = None
    log_sha256: str | None = None
    model_sha256: str | None = None
    warnings: list[str] = field(default_factory=list)  # the fit's, for the client to show once
    skipped: bool = False  # its standing model is current: not fitted again (run_id is that fit)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- the worker side ------------------------------------------------------------------------------

def fit_one(task: FitTask) -> dict[str, Any]:
    """Fit one module (see the module docstring); never raises for a bad input."""
    t0 = time.perf_counter()
    where = f"{socket.gethostname()}:{os.getpid()}"
    try:
        o = task.options
        opts = replace(o, plots=str(Path(o.plots) / task.serial) if o.plots else None, threads=1)
        s = fit_module(task.log, task.out, opts, log_sha256=task.log_sha256 or None)
        return {"ok": True, "summary": s.to_dict(), "acceptance": s.acceptance,
                "log_sha256": s.log_sha256, "model_sha256": s.model_sha256,
                "warnings": s.warnings, "elapsed_s": time.perf_counter() - t0, "worker": where}
    except TecctlError as exc:
        return {"ok": False, "error": str(exc), "elapsed_s": time.perf_counter() - t0,
                "worker": where}
    except Exception as exc:  # a bug or an odd sweep: reported per module, with where it happened
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        return {"ok": False, "error": f"unexpected {type(exc).__name__}: {exc} "
                                      f"({Path(tb.filename).name}:{tb.lineno})",
                "elapsed_s": time.perf_counter() - t0, "worker": where}


# -- the client side -------------------------------------------------------------------------------

Worker = Callable[[FitTask], dict[str, Any]]


def run_batch(logs: Sequence[str | Path], out_root: str | Path, options: FitOptions, *,
              workers: int = 1, cluster: str | None = None, db_path: str | Path | None = None,
              station: str | None = None, lot: str | None = None, force: bool = False,
              refit: bool = False, on_start: Callable[[int], None] | None = None,
              on_done: Callable[[ModuleResult], None] | None = None,
              worker_fn: Worker = fit_one) -> list[ModuleResult]:
    """Fit every sweep in ``logs`` into ``out_root/<serial>``; results in completion order.

    ``workers`` > 1: local spawn processes; ``cluster``: a Dask scheduler address
    (``tcp://host:8786``). ``on_start(n_tasks)`` is called once the checks are done,
    ``on_done(result)`` as each module finishes or fails (the record is already written).

    A module whose standing fit is current (:func:`~tecctl.record_policy.current_model`) is not
    fitted again: its result is ``skipped`` and carries that fit's run, model and verdict.
    ``refit`` fits every module (superseding current fits, replacing their outputs, as
    ``force`` does).
    """
    from tecctl.db import now_iso, open_db, sweep_sha256

    if workers < 1:
        raise ConfigError("--workers must be at least 1")
    results: list[ModuleResult] = []
    db = open_db(db_path)  # None: recording off
    locks = ExitStack()  # one fit per module at a time, held until every record is written
    try:
        tasks: list[FitTask] = []
        seen: dict[str, str] = {}

        def done(r: ModuleResult) -> None:
            results.append(r)
            if on_done is not None:
                on_done(r)

        refused: list[ModuleResult] = []  # and skipped: done before any fit starts
        settings = fit_settings(options)
        force = force or refit
        for log in logs:
            serial = Path(log).name
            try:
                serial = serial_of(log)
                if serial in seen:
                    raise ConfigError(f"module {serial} appears twice in this batch ({seen[serial]} "
                                      f"and {log}); fit one of them")
                seen[serial] = str(log)
                if db is not None:
                    locks.enter_context(module_lock(db, serial))
                    cur = None if refit else current_model(db, serial, sweep_sha256(log),
                                                           settings)
                    if cur is not None:
                        acc = cur.get("acceptance") or {}
                        refused.append(ModuleResult(
                            serial=serial, log=str(log), out=cur["model_path"], ok=True,
                            skipped=True, run_id=cur["id"], verdict=acc.get("verdict"),
                            failed_checks=list(acc.get("failed") or []), acceptance=acc or None,
                            log_sha256=cur["log_sha256"], model_sha256=cur["model_sha256"]))
                        continue
                h = precheck_fit(db, log, serial, force) if db is not None else sweep_sha256(log)
                out = Path(out_root) / serial
                refuse_nonempty_out(out, force, inputs=logs)
            except TecctlError as exc:
                refused.append(ModuleResult(serial=serial, log=str(log), out=None, ok=False,
                                            error=str(exc)))
                continue
            tasks.append(FitTask(log=str(log), out=str(out), serial=serial, options=options,
                                 log_sha256=h))
        if on_start is not None:
            on_start(len(tasks) + len(refused))
        for r in refused:
            done(r)
        started = now_iso()
        if cluster is not None:
            stream = run_dask(tasks, cluster, worker_fn)
        elif workers > 1 and len(tasks) > 1:
            stream = run_pool(tasks, workers, worker_fn)
        else:
            stream = ((t, worker_fn(t)) for t in tasks)
        for task, res in stream:
            r = ModuleResult(serial=task.serial, log=task.log, out=task.out, ok=bool(res["ok"]),
                             error=res.get("error"), elapsed_s=res.get("elapsed_s"),
                             worker=res.get("worker"), summary=res.get("summary"),
                             acceptance=res.get("acceptance"), log_sha256=res.get("log_sha256"),
                             model_sha256=res.get("model_sha256"),
                             warnings=list(res.get("warnings") or []))
            if r.acceptance is not None:
                r.verdict, r.failed_checks = r.acceptance["verdict"], r.acceptance["failed"]
            r.run_id = None if db is None else record_fit(
                db, serial=task.serial, log=task.log, out=task.out,
                budget=task.options.budget, summary=r.summary, acceptance=r.acceptance,
                log_sha256=r.log_sha256 or task.log_sha256, model_sha256=r.model_sha256,
                station=station, lot=lot, force=force, started_at=started, error=r.error,
                settings=settings, extra={"batch": {"workers": workers, "cluster": cluster,
                                                    "worker": r.worker, "elapsed_s": r.elapsed_s}})
            done(r)
    finally:
        locks.close()
        if db is not None:
            db.close()
    return results
