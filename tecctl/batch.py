"""Batch fitting: many modules' sweeps fitted serially, in local worker processes, or on a Dask
distributed cluster — with the same results whichever way (a fit is a pure function of its log,
options and seed; every fit runs with one torch thread).

Roles:

* :func:`fit_one` runs on a worker: load the log, fit the surrogate(s) and the grey-box model
  exactly as ``tecctl fit`` does, write the artifact to ``OUT/<serial>``, evaluate the acceptance
  spec, and return a JSON-able dict. It never raises for a bad sweep: a :class:`TecctlError` (or
  any exception) comes back as ``{"ok": False, "error": ...}``.
* :func:`run_batch` runs on the station (the client): checks every module before fitting
  (refit without ``--force``, a sweep changed since it was recorded, a non-empty output, a serial
  twice in one batch), dispatches, and records each result in the calibration database as it
  arrives — only the client writes the database, so cluster workers need no access to it.

Local processes (:class:`~concurrent.futures.ProcessPoolExecutor`, spawn) keep at most one fit per
worker in flight, so when a worker process dies (killed, out of memory, a native crash) the
modules that were in flight are exactly the suspects: a lone suspect is the one that died; several
are re-run one by one in a fresh single-worker pool, which pins the culprit and completes the
innocent. Every other module goes on in a new pool. On Dask, the scheduler retries a task whose
worker died and reports it (``KilledWorker``) when that keeps happening; other tasks carry on.
"""

from __future__ import annotations

import json
import os
import socket
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError, TecctlError

THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
DIED = ("worker process died while fitting this module (killed, out of memory, or a crash in "
        "native code); the other modules were not affected")


@dataclass(frozen=True)
class FitOptions:
    budget: str = "3%"
    model: str = "pinn"
    seed: int = 0
    max_epochs: int = 1000
    lags: bool = True
    u_decimation: str = "mean"
    greybox: bool = True
    plots: str | None = None  # a directory: plots go to PLOTS/<serial>
    accept: dict[str, Any] | None = None  # an AcceptanceSpec.to_dict(); None: no acceptance


@dataclass(frozen=True)
class FitTask:
    log: str
    out: str
    serial: str
    options: FitOptions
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
    summary: dict[str, Any] | None = None
    acceptance: dict[str, Any] | None = None
    log_sha256: str | None = None
    model_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- the worker side ------------------------------------------------------------------------------

def fit_one(task: FitTask) -> dict[str, Any]:
    """Fit one module (see the module docstring); never raises for a bad input."""
    t0 = time.perf_counter()
    where = f"{socket.gethostname()}:{os.getpid()}"
    try:
        out = _fit_module(task)
        out.update(ok=True, elapsed_s=time.perf_counter() - t0, worker=where)
        return out
    except TecctlError as exc:
        return {"ok": False, "error": str(exc), "elapsed_s": time.perf_counter() - t0,
                "worker": where}
    except Exception as exc:  # a bug or an odd sweep: reported per module, with where it happened
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        return {"ok": False, "error": f"unexpected {type(exc).__name__}: {exc} "
                                      f"({Path(tb.filename).name}:{tb.lineno})",
                "elapsed_s": time.perf_counter() - t0, "worker": where}


def _fit_module(task: FitTask) -> dict[str, Any]:
    from tecctl.acceptance import AcceptanceSpec, evaluate
    from tecctl.commands.fit import MODEL_CHOICES, _identify  # the same grey-box step
    from tecctl.db import artifact_sha256, sweep_sha256, tensors_sha256
    from tecctl.log import load_log
    from tecctl.surrogate.artifact import prepare_out, save_model
    from tecctl.surrogate.features import build_dataset, parse_budget, train_val_split
    from tecctl.surrogate.train import TrainConfig, fit_surrogate

    o = task.options
    if o.model not in MODEL_CHOICES:
        raise ConfigError(f"--model {o.model!r}: choose one of {', '.join(MODEL_CHOICES)}")
    log, out = Path(task.log), Path(task.out)
    h = sweep_sha256(log)
    if task.log_sha256 and h != task.log_sha256:
        raise ConfigError(f"sweep {log} changed between the batch's check and its fit")
    sweep = load_log(log)
    ds = build_dataset(sweep, u_mode=o.u_decimation)
    pool_n = len(train_val_split(ds.n)[0])
    n_budget = parse_budget(o.budget, pool_n)
    variants = ["pinn", "nn"] if o.model == "both" else [o.model]
    prepare_out(out, True)  # the client refused a non-empty one without --force
    greybox, gb_summary = (None, None) if not o.greybox else _identify(sweep, n_budget / pool_n,
                                                                       o.seed)
    plots = Path(o.plots) / task.serial if o.plots else None
    efficient: tuple[str, ...] = ()
    try:  # closed-form variants, where this tecctl has them (as `tecctl fit` dispatches them)
        from tecctl.surrogate.efficient import EFFICIENT_VARIANTS, fit_and_save

        efficient = tuple(EFFICIENT_VARIANTS)
    except ImportError:
        pass
    results: dict[str, Any] = {}
    for v in variants:
        dest = out / v if o.model == "both" else out
        if v in efficient:
            sub = (plots / v if o.model == "both" else plots) if plots is not None else None
            entry = dict(fit_and_save(ds, v, o.budget, o.seed, o.lags, dest, greybox, sub))
            entry.pop("features", None)
            meta = json.loads((dest / "meta.json").read_text())
            results[v] = {**entry, "weights_sha256": meta.get("weights_sha256"),
                          "tensors_sha256": tensors_sha256(dest)}
            continue
        res = fit_surrogate(ds, v, o.budget, seed=o.seed, lags=o.lags,
                            config=TrainConfig(max_epochs=o.max_epochs), threads=1)
        save_model(res, dest, force=True, greybox=greybox)
        written: list[str] = []
        if plots is not None:
            from tecctl.surrogate.infer import NumpySurrogate
            from tecctl.surrogate.plots import fit_plots

            sub = plots / v if o.model == "both" else plots
            written = [str(p) for p in fit_plots(res, ds, NumpySurrogate.load(dest), sub)]
        meta = json.loads((dest / "meta.json").read_text())
        results[v] = {"path": str(dest), "variant": v, "parameters": res.history["parameters"],
                      "budget": res.budget, "epochs": res.history["epochs"],
                      "best_epoch": res.history["best_epoch"], "metrics": res.metrics,
                      "plots": written, "weights_sha256": meta["weights_sha256"],
                      "tensors_sha256": tensors_sha256(dest)}
    summary = {"log": str(log), "out": str(out), "module": ds.source.get("module"),
               "seed": o.seed, "lags": o.lags, "models": results, "greybox": gb_summary}
    acceptance = None
    if o.accept is not None:
        spec = AcceptanceSpec.from_dict(o.accept)
        acceptance = evaluate(spec, summary, out, sweep.meta.get("module"),
                              sweep.meta.get("preset"),
                              step_plot=plots / "step.png" if plots is not None else None)
    if sweep_sha256(log) != h:
        raise ConfigError(f"sweep {log} changed while it was being fitted")
    return {"summary": summary, "acceptance": acceptance, "log_sha256": h,
            "model_sha256": artifact_sha256(out)}


# -- checks and records (shared with single-module `tecctl fit`) ----------------------------------

def serial_of(log: str | Path) -> str:
    """The module serial a sweep log carries (meta.json ``module``), else its directory's name."""
    p = Path(log)
    try:
        meta = json.loads((p / "meta.json").read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: not a tecctl log (no meta.json)") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p / 'meta.json'}: unreadable ({exc})") from None
    serial = meta.get("module") if isinstance(meta, dict) else None
    return str(serial) if serial else p.resolve().name


def precheck_fit(db: Any, log: str | Path, serial: str | None, force: bool) -> str:
    """Refuse what would overwrite or misattribute a record (unless ``force``); the sweep's hash.

    * the module already has a standing fit: refused (``--force`` refits; the old record stays,
      marked superseded);
    * the sweep's content differs from the hash recorded when it was swept (or last fitted):
      refused (``--force`` fits it anyway, recording the new hash).
    """
    from tecctl.db import sweep_sha256

    h = sweep_sha256(log)
    if force:
        return h
    if serial is not None:
        cur = db.current_fit(serial)
        if cur is not None:
            raise ConfigError(
                f"module {serial} was already fitted (run {cur['id']} on {cur['finished_at']} at "
                f"{cur['station']}, verdict {cur['verdict'] or 'none'}, model "
                f"{cur['model_path']}); refusing to refit it: use --force (the earlier record is "
                "kept, marked superseded)")
    last = db.last_sweep_hash(log)
    if last is not None and last["log_sha256"] != h:
        raise ConfigError(
            f"sweep {log} changed since it was recorded (run {last['id']} {last['kind']} on "
            f"{last['finished_at']}: sha256 {last['log_sha256'][:12]}…, now {h[:12]}…); re-sweep "
            "the module, or --force to fit the changed log")
    return h


def record_fit(db: Any, *, serial: str | None, log: str | Path, out: str | Path,
               budget: str, summary: dict[str, Any] | None, acceptance: dict[str, Any] | None,
               log_sha256: str | None, model_sha256: str | None, station: str | None,
               lot: str | None, force: bool, started_at: str | None = None,
               error: str | None = None, extra: dict[str, Any] | None = None) -> int:
    """One fit's record (ok with metrics and verdict, or failed with its error)."""
    metrics: dict[str, Any] = {}
    details: dict[str, Any] = dict(extra or {})
    if summary is not None:
        metrics = {v: r["metrics"] for v, r in summary.get("models", {}).items()}
        if summary.get("greybox") is not None:
            gb = summary["greybox"]
            metrics["greybox"] = {k: gb.get(k) for k in ("ok", "validation_rmse_mk",
                                                          "train_rmse_mk", "fraction_used",
                                                          "at_bounds", "fit_time_s", "error")}
        if acceptance is not None and acceptance.get("closed_loop"):
            metrics["closed_loop"] = acceptance["closed_loop"]
        details.update(seed=summary.get("seed"), lags=summary.get("lags"), models={
            v: {k: r.get(k) for k in ("path", "epochs", "best_epoch", "weights_sha256",
                                      "tensors_sha256", "plots", "budget")}
            for v, r in summary.get("models", {}).items()})
        if acceptance is not None and acceptance.get("step_plot"):
            details["step_plot"] = acceptance["step_plot"]
    return int(db.record(
        "fit", serial=serial, station=station, lot=lot, status="ok" if error is None else "failed",
        error=error, log_path=log, log_sha256=log_sha256,
        model_path=out if error is None else None, model_sha256=model_sha256, budget=budget,
        metrics=metrics, verdict=acceptance["verdict"] if acceptance else None,
        acceptance=acceptance, details=details, started_at=started_at,
        supersede=force and error is None))


# -- the client side -------------------------------------------------------------------------------

Worker = Callable[[FitTask], dict[str, Any]]


def run_batch(logs: Sequence[str | Path], out_root: str | Path, options: FitOptions, *,
              workers: int = 1, cluster: str | None = None, db_path: str | Path | None = None,
              station: str | None = None, lot: str | None = None, force: bool = False,
              on_start: Callable[[int], None] | None = None,
              on_done: Callable[[ModuleResult], None] | None = None,
              worker_fn: Worker = fit_one) -> list[ModuleResult]:
    """Fit every sweep in ``logs`` into ``out_root/<serial>``; results in completion order.

    ``workers`` > 1: local spawn processes; ``cluster``: a Dask scheduler address
    (``tcp://host:8786``). ``on_start(n_tasks)`` is called once the checks are done,
    ``on_done(result)`` as each module finishes or fails (the record is already written).
    """
    from tecctl.db import now_iso, open_db, sweep_sha256

    if workers < 1:
        raise ConfigError("--workers must be at least 1")
    results: list[ModuleResult] = []
    db = open_db(db_path)  # None: recording off
    try:
        tasks: list[FitTask] = []
        seen: dict[str, str] = {}

        def done(r: ModuleResult) -> None:
            results.append(r)
            if on_done is not None:
                on_done(r)

        refused: list[ModuleResult] = []
        for log in logs:
            serial = Path(log).name
            try:
                serial = serial_of(log)
                if serial in seen:
                    raise ConfigError(f"module {serial} appears twice in this batch ({seen[serial]} "
                                      f"and {log}); fit one of them")
                seen[serial] = str(log)
                h = precheck_fit(db, log, serial, force) if db is not None else sweep_sha256(log)
                out = Path(out_root) / serial
                if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
                    raise ConfigError(f"output {out} exists and is not empty (use --force to "
                                      "overwrite)")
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
            stream = _run_dask(tasks, cluster, worker_fn)
        elif workers > 1 and len(tasks) > 1:
            stream = _run_pool(tasks, workers, worker_fn)
        else:
            stream = ((t, worker_fn(t)) for t in tasks)
        for task, res in stream:
            r = ModuleResult(serial=task.serial, log=task.log, out=task.out, ok=bool(res["ok"]),
                             error=res.get("error"), elapsed_s=res.get("elapsed_s"),
                             worker=res.get("worker"), summary=res.get("summary"),
                             acceptance=res.get("acceptance"), log_sha256=res.get("log_sha256"),
                             model_sha256=res.get("model_sha256"))
            if r.acceptance is not None:
                r.verdict, r.failed_checks = r.acceptance["verdict"], r.acceptance["failed"]
            r.run_id = None if db is None else record_fit(
                db, serial=task.serial, log=task.log, out=task.out,
                budget=task.options.budget, summary=r.summary, acceptance=r.acceptance,
                log_sha256=r.log_sha256 or task.log_sha256, model_sha256=r.model_sha256,
                station=station, lot=lot, force=force, started_at=started, error=r.error,
                extra={"batch": {"workers": workers, "cluster": cluster, "worker": r.worker,
                                 "elapsed_s": r.elapsed_s}})
            done(r)
    finally:
        if db is not None:
            db.close()
    return results


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned workers inherit one BLAS / OpenMP thread each (set before they import numpy)."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: "1" for k in THREAD_ENV})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _run_pool(tasks: list[FitTask], workers: int, fn: Worker
              ) -> Iterator[tuple[FitTask, dict[str, Any]]]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    pending: deque[FitTask] = deque(tasks)
    suspects: deque[FitTask] = deque()

    def died(t: FitTask) -> dict[str, Any]:
        return {"ok": False, "error": DIED, "worker": "?"}

    with _single_threaded_children():
        while pending or suspects:
            if suspects:  # run each suspect alone: the one that kills its pool is the culprit
                t = suspects.popleft()
                with ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker) as solo:
                    try:
                        yield t, solo.submit(fn, t).result()
                    except BrokenProcessPool:
                        yield t, died(t)
                continue
            pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker)
            inflight: dict[Future[dict[str, Any]], FitTask] = {}
            broken: list[FitTask] = []
            try:
                while (pending or inflight) and not broken:
                    while pending and len(inflight) < workers:
                        t = pending.popleft()
                        try:
                            inflight[pool.submit(fn, t)] = t
                        except BrokenProcessPool:
                            pending.appendleft(t)
                            break
                    done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                    for f in done:
                        t = inflight.pop(f)
                        try:
                            res = f.result()
                        except BrokenProcessPool:
                            broken.append(t)
                            continue
                        except Exception as exc:  # e.g. a result that cannot be pickled
                            res = {"ok": False, "error": f"worker error {type(exc).__name__}: "
                                                         f"{exc}"}
                        yield t, res
                broken.extend(inflight.values())  # in flight when the pool broke
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            if len(broken) == 1:
                yield broken[0], died(broken[0])
            else:
                suspects.extend(broken)


def _run_dask(tasks: list[FitTask], address: str, fn: Worker
              ) -> Iterator[tuple[FitTask, dict[str, Any]]]:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - a declared dependency
        raise ConfigError("--cluster needs dask.distributed (pip install 'dask[distributed]')"
                          ) from None
    try:
        client = Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    try:
        futures = {client.submit(fn, t, key=f"{t.key()}-{os.getpid()}-{time.time_ns()}",
                                 pure=False): t for t in tasks}
        with client.as_current():  # as_completed finds the client here (not set as default)
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    res = fut.result()
                except Exception as exc:  # KilledWorker (the worker died, again), lost worker…
                    name = type(exc).__name__
                    msg = DIED if name == "KilledWorker" else f"worker error {name}: {exc}"
                    res = {"ok": False, "error": msg, "worker": "?"}
                yield t, res
    finally:
        client.close()
