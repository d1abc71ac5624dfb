"""When a fit may be recorded, and what its record holds — the policy over :mod:`tecctl.db`
shared by single-module ``tecctl fit`` (:class:`SingleFitRecord`) and the batch engine
(:func:`tecctl.batch.run_batch`, which calls :func:`precheck_fit` and :func:`record_fit`).

* Before a fit: a module with a standing fit is not refitted without ``--force``, and a sweep
  whose content changed since it was recorded is not fitted without it (:func:`precheck_fit`).
* After it: one ``fit`` run per module — metrics per surrogate and the grey-box model, the
  acceptance verdict, and (with ``--force``) the earlier record marked superseded
  (:func:`record_fit`). A failed fit is recorded too, with its error.
* Throughout: one fit of a module at a time (:func:`module_lock`); a serial is checked by
  :mod:`tecctl.serials` wherever it comes from (:func:`serial_of`).
"""

from __future__ import annotations

import json
from contextlib import AbstractContextManager, ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tecctl.errors import ConfigError
from tecctl.serials import validate_serial

if TYPE_CHECKING:
    from tecctl.db import CalibrationDB
    from tecctl.fitting import FitSummary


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
    if serial is not None:  # a serial names files (OUT/<serial>): never a path
        return validate_serial(serial, f"{p / 'meta.json'}: module")
    return validate_serial(p.resolve().name, f"{p}: no module in meta.json, and the directory's "
                                             "name")


def module_lock(db: CalibrationDB, serial: str) -> AbstractContextManager[None]:
    """An exclusive lock on fitting ``serial`` against the record ``db`` (a file in
    ``.<db name>.locks/`` beside it): a second fit of the module, from any process on this
    host, is refused at once with one line instead of racing the first to the record."""
    from tecctl.durable import file_lock

    serial = validate_serial(serial)
    where = db.path.parent / f".{db.path.name}.locks" / f"{serial}.lock"
    return file_lock(where, f"module {serial} is being fitted by another tecctl process; "
                            "wait for it to finish")


#: FitOptions fields that do not change the model a fit writes (where plots go; torch threads,
#: which a batch pins to one anyway)
NOT_SETTINGS = ("plots", "threads")


def fit_settings(options: Any) -> dict[str, Any]:
    """What a model depends on besides its sweep: a :class:`~tecctl.fitting.FitOptions` as a
    JSON-able dict, less :data:`NOT_SETTINGS` (recorded with each fit; compared by
    :func:`current_model`)."""
    from dataclasses import asdict

    return json.loads(json.dumps({k: v for k, v in asdict(options).items()
                                  if k not in NOT_SETTINGS}, sort_keys=True))


def current_model(db: CalibrationDB, serial: str, log_sha256: str,
                  settings: dict[str, Any]) -> dict[str, Any] | None:
    """The module's standing fit when it is current — made from a sweep with this content hash
    and with these :func:`fit_settings`, its model still on disk — else None (a batch refits
    only what is not current)."""
    cur = db.current_fit(serial)
    if cur is None or cur["log_sha256"] != log_sha256:
        return None
    if (cur.get("details") or {}).get("fit_settings") != settings:
        return None
    model = cur.get("model_path")
    return cur if model and Path(model).is_dir() else None


def precheck_fit(db: CalibrationDB, log: str | Path, serial: str | None, force: bool) -> str:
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


def record_fit(db: CalibrationDB, *, serial: str | None, log: str | Path, out: str | Path,
               budget: str, summary: dict[str, Any] | None, acceptance: dict[str, Any] | None,
               log_sha256: str | None, model_sha256: str | None, station: str | None,
               lot: str | None, force: bool, started_at: str | None = None,
               error: str | None = None, extra: dict[str, Any] | None = None,
               settings: dict[str, Any] | None = None) -> int:
    """One fit's record (ok with metrics and verdict, or failed with its error); the run id.

    ``summary`` is a :meth:`FitSummary.to_dict` (None for a failed fit); ``settings`` its
    :func:`fit_settings` (what :func:`current_model` compares)."""
    metrics: dict[str, Any] = {}
    details: dict[str, Any] = dict(extra or {})
    if settings is not None:
        details["fit_settings"] = settings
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
    if acceptance is not None:  # the record's verdict column holds pass/fail (any non-pass)
        details["acceptance_verdict"] = acceptance["verdict"]
    return int(db.record(
        "fit", serial=serial, station=station, lot=lot, status="ok" if error is None else "failed",
        error=error, log_path=log, log_sha256=log_sha256,
        model_path=out if error is None else None, model_sha256=model_sha256, budget=budget,
        metrics=metrics,
        verdict=None if not acceptance else "pass" if acceptance["verdict"] == "pass" else "fail",
        acceptance=acceptance, details=details, started_at=started_at,
        supersede=force and error is None))


class SingleFitRecord:
    """Single-module ``tecctl fit``'s calibration record: the checks before it fits (refit,
    changed sweep) at construction, the record after (:meth:`finish`). With recording off
    (``--db none``) it only hashes the sweep."""

    def __init__(self, log: Path, db: str | Path | None, station: str | None, lot: str | None,
                 force: bool) -> None:
        from tecctl.db import now_iso, open_db, sweep_sha256

        self.log, self.station, self.lot, self.force = log, station, lot, force
        self._locks = ExitStack()
        self.db = open_db(db)
        try:
            self.serial = serial_of(log)
            if self.db is not None:  # held from the checks to the record (close)
                self._locks.enter_context(module_lock(self.db, self.serial))
            self.started = now_iso()
            self.log_sha256 = (precheck_fit(self.db, log, self.serial, force)
                               if self.db is not None else sweep_sha256(log))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self.db is not None:
            self.db.close()
            self.db = None
        self._locks.close()

    def finish(self, summary: FitSummary, budget: str,
               settings: dict[str, Any] | None = None) -> dict[str, Any] | None:
        """Record the fit (and close the database); the summary's ``record`` entry (None when
        recording is off)."""
        if self.db is None:
            return None
        try:
            run = record_fit(self.db, serial=self.serial, log=self.log, out=summary.out,
                             budget=budget, summary=summary.to_dict(),
                             acceptance=summary.acceptance, log_sha256=self.log_sha256,
                             model_sha256=summary.model_sha256, station=self.station,
                             lot=self.lot, force=self.force, started_at=self.started,
                             settings=settings)
            return {"db": str(self.db.path), "run": run, "module": self.serial}
        finally:
            self.close()
