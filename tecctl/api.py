"""tecctl's Python API: sweep, fit, tune and control a module, and read the calibration record,
from a script or a notebook — the same code the command line runs (``tecctl excite``, ``fit``,
``tune`` and ``control`` parse their options, call these, and print what comes back).

Every call that drives or fits a module records it in the calibration record, as the command
does: by default the record the CLI uses (``./tecctl.db``, or ``TECCTL_DB``; ``"none"`` turns
it off), or the path (or open :class:`Record`) given as ``record=``; ``record=None`` records
nothing. Importing this module is cheap: torch, the drivers and the fitting code are imported by
the calls that need them.

Example (a simulated module, fast settings)::

    from tecctl import api
    sim = api.driver("sim", module="SN0001")
    sweep = api.sweep(sim, "calibration-small", "runs/SN0001")
    fit = api.fit(sweep.path, "models/SN0001", budget="3%")
    run = api.control(sim, "arxk+pid", "step")          # the record finds SN0001's model
    api.record().module("SN0001")

Errors are :class:`~tecctl.errors.TecctlError` subclasses with a one-line message (the CLI's
``error:`` line; ``exit_code`` is the CLI's exit status). Every way out of a call that drives a
module, an exception or Ctrl-C included, leaves the TEC output disabled.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tecctl.errors import ConfigError, DatabaseError, TecctlError

if TYPE_CHECKING:
    from tecctl.batch import ModuleResult
    from tecctl.control.tuning import TuneResult
    from tecctl.db import CalibrationDB
    from tecctl.driver import Limits
    from tecctl.fitting import FitProgress, FitSummary
    from tecctl.model_record import FoundModel

__all__ = [
    "DEFAULT_RECORD", "BatchSummary", "ControlSummary", "DriverSpec", "Record", "SweepSummary",
    "TuneSummary", "check_board", "control", "driver", "fit", "fit_batch", "record", "sweep",
    "tune",
]

#: ``record=`` default: the record the CLI uses (``./tecctl.db``, ``TECCTL_DB``; ``none``: off)
DEFAULT_RECORD = "default"

#: ``say(markup)``: a line for the person at the terminal (rich markup); the CLI prints it on
#: stderr, the default prints it there too
Say = Callable[[str], None]


def _stderr(line: str) -> None:
    from rich.console import Console

    Console(stderr=True).print(line, highlight=False, soft_wrap=True)


def _stop_reason(exc: BaseException) -> str:
    """What a log's ``end_reason`` says for an interrupt: the signal's (the CLI's
    ``Terminated`` carries one), else Ctrl-C's."""
    return str(getattr(exc, "reason", None) or "interrupted (Ctrl-C)")


# -- drivers ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriverSpec:
    """How to build a driver (nothing is opened until a call drives it; each call builds a
    fresh one). Make one with :func:`driver`."""

    name: str
    limits: Limits
    module: str | None = None
    preset: str = "paper"
    realtime: bool = False
    polarity: str = "normal"
    seed: int | None = None
    link: dict[str, Any] = field(default_factory=dict)  # port, address, baud, … and defect

    @property
    def cls(self) -> type[Any]:
        from tecctl.driver import get_driver_class

        return get_driver_class(self.name)

    @property
    def simulated(self) -> bool:
        return bool(self.cls.simulated)

    def build(self, seed: int | None = None, **options: Any) -> Any:
        """A new, not yet open driver (``seed``: the simulator's, over this spec's; ``options``:
        more of the driver's own, e.g. the simulator's ``aging`` and ``hours``)."""
        from tecctl.driver_setup import build_driver

        return build_driver(self.cls, self.limits, preset=self.preset, module=self.module,
                            seed=self.seed if seed is None else seed, realtime=self.realtime,
                            polarity=self.polarity, **self.link, **options)


def driver(name: str = "sim", *, module: str | None = None, preset: str = "paper",
           seed: int | None = None, realtime: bool = False, polarity: str = "normal",
           current_limit: float = 1.5, tc_min: float = -5.0, tc_max: float | None = None,
           defect: str | None = None, **link: Any) -> DriverSpec:
    """A :class:`DriverSpec`: driver ``name`` (see ``tecctl drivers``), the module's serial
    (on ``sim`` it also seeds a reproducible ±10 % spread), the safety limits (A, °C; the Tc
    window's upper edge defaults to 75 °C) and the link options (``port``, ``address``,
    ``baud``, ``interface``, ``channel``, ``timeout``). Bad limits or serial: ConfigError."""
    from tecctl.driver import DEFAULT_TC_MAX_C
    from tecctl.driver_setup import make_limits
    from tecctl.serials import validate_serial

    if module is not None:
        validate_serial(module, "module")
    limits = make_limits(current_limit, tc_min, DEFAULT_TC_MAX_C if tc_max is None else tc_max)
    options = {k: v for k, v in {**link, "defect": defect}.items() if v is not None}
    return DriverSpec(name=name, limits=limits, module=module, preset=preset, realtime=realtime,
                      polarity=polarity, seed=seed, link=options)


def _spec(drv: DriverSpec | str) -> DriverSpec:
    return driver(drv) if isinstance(drv, str) else drv


def check_board(drv: Any, skip: bool = False, say: Say | None = None) -> Any:
    """The commissioning check on an *open* board driver before it drives the module (nothing on
    the simulator, or with ``skip``): a line to ``say`` when it passes, CommissioningFailed
    (exit 9, the fix in its line) when it does not. Returns the check's result, or None."""
    if skip or getattr(drv, "simulated", False):
        return None
    from tecctl.commission import commission
    from tecctl.errors import CommissioningFailed

    res = commission(drv)
    if not res.ok:
        raise CommissioningFailed(f"check failed: {res.failure()}", res)
    (say or _stderr)(f"[dim]check: {res.summary()} ({res.duration_s:.1f} s, "
                     f"{1e3 * res.excursion_k:.0f} mK)[/]")
    return res


# -- the calibration record ---------------------------------------------------------------------
class Record:
    """A small facade over the calibration record (:class:`tecctl.db.CalibrationDB`): the
    modules, one module's runs, tunes and deployments, and its current accepted model. Open it
    with :func:`record`; close it (or use it as a context manager) when done."""

    def __init__(self, db: CalibrationDB) -> None:
        self.db = db

    @property
    def path(self) -> Path:
        return Path(self.db.path)

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> Record:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def modules(self, lot: str | None = None, retired: bool = False) -> list[dict[str, Any]]:
        """One summary row per module (``tecctl modules list``)."""
        return self.db.modules(lot=lot, retired=retired)

    def module(self, serial: str) -> dict[str, Any]:
        """Everything recorded of one module (``tecctl modules show --json``): ``module``,
        ``runs`` (sweeps, fits, control runs, oldest first), ``tunes``, ``deployments``,
        ``corrections``. Unknown serial: ConfigError."""
        from tecctl.db import deployments, tunes

        mod = self.db.module(serial)
        if mod is None:
            raise ConfigError(f"module {serial} is not in {self.db.path}")
        return {"module": mod, "runs": self.db.runs(serial), "tunes": tunes(self.db, serial),
                "deployments": deployments(self.db, serial),
                "corrections": self.db.corrections(serial)}

    def runs(self, serial: str | None = None, kind: str | None = None) -> list[dict[str, Any]]:
        """The recorded runs (of ``serial``; of ``kind``: excite, fit, control), oldest first."""
        return self.db.runs(serial, kind)

    def tunes(self, serial: str | None = None) -> list[dict[str, Any]]:
        from tecctl.db import tunes

        return tunes(self.db, serial)

    def current_fit(self, serial: str) -> dict[str, Any] | None:
        """The module's standing fit (recorded ok, not superseded), accepted or not."""
        return self.db.current_fit(serial)

    def accepted_model(self, serial: str) -> Path | None:
        """The directory of the module's current accepted model, checked against its recorded
        hash (ConfigError when it is missing, changed, or the standing fit was not accepted);
        None when the module has no standing fit."""
        from tecctl.model_record import accepted_model

        found = accepted_model(self.db, serial)
        return None if found is None else found.path


def record(path: str | Path | None = None) -> Record:
    """Open the calibration record at ``path`` (default ``./tecctl.db`` or ``TECCTL_DB``)."""
    from tecctl.db import CalibrationDB

    return Record(CalibrationDB(path))


@contextmanager
def _record_db(rec: Any) -> Iterator[CalibrationDB | None]:
    """The :class:`~tecctl.db.CalibrationDB` of a ``record=`` argument; one this opened is
    closed on the way out, one given open is left open."""
    from tecctl.db import CalibrationDB, open_db

    if rec is None:
        yield None
        return
    if isinstance(rec, Record):
        yield rec.db
        return
    if isinstance(rec, CalibrationDB):
        yield rec
        return
    db = open_db(None if rec == DEFAULT_RECORD else rec)
    try:
        yield db
    finally:
        if db is not None:
            db.close()


def _record_path(rec: Any) -> str | Path | None:
    """A ``record=`` argument as a path for code that opens the record itself ('none': off)."""
    if rec is None:
        return "none"
    if isinstance(rec, Record):
        return rec.path
    from tecctl.db import CalibrationDB

    if isinstance(rec, CalibrationDB):
        return rec.path
    return None if rec == DEFAULT_RECORD else rec


# -- sweep --------------------------------------------------------------------------------------
#: ``progress(samples_done, samples_total, sample, current_a)`` of a sweep
SweepProgress = Callable[[int, int, Any, float], None]


@dataclass
class SweepSummary:
    """What :func:`sweep` wrote. ``to_dict()`` is ``tecctl excite --json``."""

    path: Path  # the log directory
    samples: int  # taken by this call
    runs: int
    duration_s: float
    driver: str
    module: str | None
    profile: str
    complete: bool = True
    resumed_after_runs: int | None = None  # --resume: the log's whole runs kept
    log_samples: int | None = None  # --resume: the log's samples in all
    record_run: int | None = None  # its run id in the calibration record (None: not recorded)
    probe_s: float = 0.0  # a designed profile's probe before the sweep (s)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"log": str(self.path), "samples": self.samples, "runs": self.runs,
                             "duration_s": round(self.duration_s, 3),
                             "probe_s": round(self.probe_s, 3), "driver": self.driver,
                             "module": self.module, "profile": self.profile,
                             "complete": self.complete, "record_run": self.record_run}
        if self.resumed_after_runs is not None:
            d |= {"resumed_after_runs": self.resumed_after_runs, "log_samples": self.log_samples}
        return d


def sweep(driver: DriverSpec | str, profile: str = "calibration", out: str | Path | None = None,
          *, seed: int | None = None, duration: float | None = None, force: bool = False,
          resume: str | Path | None = None, check: bool = True, station: str | None = None,
          lot: str | None = None, record: Any = DEFAULT_RECORD,
          progress: SweepProgress | None = None, say: Say | None = None) -> SweepSummary:
    """Drive an excitation profile through the driver and log every sample (``tecctl excite``).

    :param profile: a profile name (``tecctl profiles``) or a TOML path.
    :param out: the log directory (meta.json + samples.csv, written as samples arrive).
    :param resume: instead of ``out``: an interrupted sweep's log, continued at its last run
        boundary (same profile, driver, module and limits).
    :param check: run the commissioning check first on a board.
    A designed profile (``line``) first runs a short probe on the driver and designs the sweep
    for this module from it (meta.json records both); it is never resumed (designed anew).
    :returns: the :class:`SweepSummary`. An interrupted sweep keeps what it took (marked
        incomplete, said to ``say``) and re-raises; one that never took a sample leaves nothing.
    """
    from tecctl.control.period import require_sweep_period
    from tecctl.db import sweep_sha256, try_record
    from tecctl.design import choose_profile, design_profile, run_probe
    from tecctl.errors import LimitTrip
    from tecctl.log.writer import LogWriter
    from tecctl.profiles import Profile
    from tecctl.sweep import SENSOR_COLUMNS, run_sweep

    say = say or _stderr
    spec = _spec(driver)
    resume = Path(resume) if resume is not None else None
    out = Path(out) if out is not None else None
    if duration is not None and not duration > 0:
        raise ConfigError("--duration must be positive")
    if resume is not None and out is not None and resume.resolve() != out.resolve():
        raise ConfigError(f"--resume {resume} and --out {out}: a resumed sweep continues "
                          "its own log; give one of them")
    if resume is not None and force:
        raise ConfigError("--resume and --force exclude each other (--force starts over)")
    out = resume if resume is not None else out
    if out is None:
        raise ConfigError("give --out DIR (a new log) or --resume DIR (an interrupted one)")
    limits, module, name = spec.limits, spec.module, spec.name
    chosen = choose_profile(profile, seed=seed, duration=duration, max_current=limits.current_a)
    doc, source, period = chosen.doc, chosen.source, chosen.period
    prof_name, prof_seed = chosen.name, chosen.seed
    prof: Profile | None = chosen.profile  # None: designed on the driver once the probe has run
    cls = spec.cls
    drv = spec.build(seed=prof_seed)
    require_sweep_period(drv, period, name)  # before the board is touched
    with _record_db(record) as db:  # fail fast on an unreadable or newer-schema record
        meta = {
            "kind": "sweep", "module": module, "driver": name,
            "preset": spec.preset if cls.simulated else None, "defect": spec.link.get("defect"),
            "profile": prof_name, "profile_source": source, "profile_seed": prof_seed,
            "sample_period_s": period, "limits": limits.__dict__,
        }
        first_run = 0
        if resume is not None:
            if prof is None:  # its runs were designed from a probe of that session
                raise ConfigError(f"--resume {resume}: a designed profile ({prof_name}) is "
                                  "designed anew on every sweep; re-run it (it is short)")
            from tecctl.resume import resume_point

            first_run = resume_point(resume, meta, prof)
            writer = LogWriter.resume(resume, first_run, updates={})
        else:
            writer = LogWriter(out, meta, with_truth=cls.simulated, force=force,
                               extra_columns=list(SENSOR_COLUMNS))
        complete, reason = False, "interrupted"
        probe_s = 0.0
        try:
            with drv:
                writer.meta["device"] = drv.describe()
                checked = check_board(drv, skip=not check, say=say)
                if checked is not None:
                    writer.meta["check"] = checked.to_dict()
                if prof is None:
                    probe = run_probe(drv, limits.current_a, period)
                    probe_s = probe.duration_s
                    writer.meta["probe"] = probe.to_dict()
                    prof, design = design_profile(doc, source, probe, limits.current_a,
                                                  seed=prof_seed, duration=duration)
                    writer.meta["design"] = design
                n_total = sum(len(r.current) for r in prof.runs[first_run:])

                def show(n: int, s: Any, i: float) -> None:
                    if progress is not None:
                        progress(n, n_total, s, i)

                res = run_sweep(drv, prof, writer, progress=show, first_run=first_run)
            complete, reason = True, "completed"
        except LimitTrip as exc:
            reason = f"limit trip: {exc}"
            raise
        except TecctlError as exc:
            reason = f"{type(exc).__name__}: {exc}"
            raise
        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP (commands.common)
            reason = _stop_reason(exc)
            raise
        except Exception as exc:
            reason = f"unexpected {type(exc).__name__}: {exc}"
            raise
        finally:
            kept: Path | None
            if not complete and writer.n_samples == 0 and resume is None:
                writer.discard()  # a run that never started leaves nothing to trip a retry
                kept = None
            else:
                writer.close(complete, reason, extra={"clamped_commands": drv.clamped_commands})
                kept = writer.path  # OUT, or beside it when an incomplete run did not replace it
            rid, why = try_record(db, "excite", serial=module, station=station, lot=lot,
                                  status="ok" if complete else "failed",
                                  error=None if complete else reason, log_path=kept,
                                  log_sha256=None if kept is None else sweep_sha256(kept),
                                  metrics={"samples": writer.n_samples},
                                  details={"driver": name, "profile": prof_name,
                                           "profile_seed": prof_seed, "preset": meta["preset"]})
            if not complete:
                if why is not None:  # the run's own error is the one line; this one is extra
                    say(f"[yellow]warning: sweep not recorded in the calibration record: "
                        f"{why}[/]")
                if kept is not None:  # else nothing was written: the error is all there is
                    left = "" if kept == out else f"; {out} left as it was"
                    say(f"[yellow]{writer.n_samples} samples kept in {kept} (marked "
                        f"incomplete){left}; `tecctl excite --resume {kept}` continues it[/]")
    if why is not None:  # a sweep the record does not know is a lost record: fail
        raise DatabaseError(f"sweep written to {out} but not recorded in the calibration "
                            f"record: {why}")
    return SweepSummary(path=out, samples=res.samples, runs=res.runs, duration_s=res.duration_s,
                        driver=name, module=module, profile=prof_name,
                        resumed_after_runs=first_run if resume is not None else None,
                        log_samples=writer.n_samples if resume is not None else None,
                        record_run=rid, probe_s=probe_s)


# -- fit ----------------------------------------------------------------------------------------
def fit(log: str | Path, out: str | Path, budget: str = "100%", model: str = "arxk", *,
        seed: int = 0, max_epochs: int = 1000, lags: bool = True, u_decimation: str = "mean",
        greybox: bool = True, plots: str | Path | None = None, threads: int = 2,
        accept: str | Path | None = None, force: bool = False, refit: bool = False,
        station: str | None = None, lot: str | None = None, record: Any = DEFAULT_RECORD,
        progress: FitProgress | None = None) -> FitSummary:
    """Fit one module's surrogate on a data budget and judge it by an acceptance spec
    (``tecctl fit LOG``).

    :param log: the sweep log directory (``tecctl excite`` / :func:`sweep`).
    :param out: the model directory (safetensors + JSON), swapped in complete.
    :param budget: a percentage of the training pool (``"3%"``), a sample count (``"293"``), or
        a sweep time (``"120s"``: what the sweep's first 120 s hold, grey-box included).
    :param model: arxk (default), arx, ridge, pinn, physfeat, nn, or both (pinn and nn).
    :param greybox: identify the three-node grey-box model too (seconds; the estimators' model).
    :param accept: acceptance spec name or TOML path; None: the shipped default; ``"none"``: skip.
    :param refit: fit again a module whose fit stands (the earlier one is superseded).
    :param progress: ``progress(stage, fraction)`` (stages: load, greybox, fit <variant>,
        accept, done).
    :returns: the :class:`~tecctl.fitting.FitSummary`; ``.verdict`` is pass / reject /
        model-unidentified / unchecked (None: no spec), ``.record`` where it was recorded, and
        ``.warnings`` what went wrong without stopping the fit (not printed).
    """
    from dataclasses import replace

    from tecctl.acceptance import spec_option
    from tecctl.fitting import FitOptions, fit_module, load_fit_inputs, refuse_nonempty_out
    from tecctl.record_policy import SingleFitRecord, fit_settings

    log, out = Path(log), Path(out)
    options = FitOptions(budget=budget, model=model, seed=seed, max_epochs=max_epochs,
                         lags=lags, u_decimation=u_decimation, greybox=greybox,
                         plots=str(plots) if plots is not None else None, threads=threads)
    inputs = load_fit_inputs(log, options)  # a bad sweep or budget fails before --out
    spec = spec_option(accept)
    options = replace(options, accept=spec.to_dict() if spec is not None else None)
    force = force or refit
    rec = SingleFitRecord(log, _record_path(record), station, lot, force)
    try:
        refuse_nonempty_out(out, force, inputs=[log])  # never the log, cwd, or a stranger's
        summary = fit_module(inputs, out, options, progress, log_sha256=rec.log_sha256)
        summary.record = rec.finish(summary, budget, fit_settings(options))
    finally:
        rec.close()
    return summary


# -- fit a batch --------------------------------------------------------------------------------
@dataclass
class BatchSummary:
    """What :func:`fit_batch` did: one :class:`~tecctl.batch.ModuleResult` per log in
    ``results`` (completion order). ``to_dict()`` is ``tecctl fit LOG LOG ... --json``."""

    out: Path  # the models' root: each module's model is OUT/<serial>
    results: list[ModuleResult]
    workers: int | None = None  # as asked (None: one process)
    cluster: str | None = None

    @property
    def failed(self) -> list[ModuleResult]:
        """Modules that could not be fitted (refused, a bad sweep, a worker that died)."""
        return [r for r in self.results if not r.ok]

    @property
    def skipped(self) -> list[ModuleResult]:
        """Modules whose standing fit is current: not fitted again (``refit`` fits them)."""
        return [r for r in self.results if r.skipped]

    @property
    def fitted(self) -> list[ModuleResult]:
        """Modules this batch fitted."""
        return [r for r in self.results if r.ok and not r.skipped]

    @property
    def accepted(self) -> list[ModuleResult]:
        """Modules whose fit (this batch's, or the current one it skipped) passed its spec."""
        return [r for r in self.results if r.verdict == "pass"]

    @property
    def rejected(self) -> list[ModuleResult]:
        """Fitted (or current) but not accepted: reject, model-unidentified or unchecked."""
        return [r for r in self.results if r.ok and r.verdict not in (None, "pass")]

    def to_dict(self) -> dict[str, Any]:
        def result(r: ModuleResult) -> dict[str, Any]:
            models = (r.summary or {}).get("models", {})
            return ({k: v for k, v in r.to_dict().items() if k != "summary"}
                    | {"models": {m: {"path": x["path"], "metrics": x["metrics"],
                                      "tensors_sha256": x["tensors_sha256"]}
                                  for m, x in models.items()}})

        return {"out": str(self.out), "workers": self.workers, "cluster": self.cluster,
                "modules": len(self.results), "fitted": len(self.fitted),
                "skipped": len(self.skipped), "failed": len(self.failed),
                "accepted": len(self.accepted), "rejected": len(self.rejected),
                "results": [result(r) for r in self.results]}


def fit_batch(logs: Sequence[str | Path], out: str | Path, budget: str = "100%",
              model: str = "arxk", *, seed: int = 0, max_epochs: int = 1000, lags: bool = True,
              u_decimation: str = "mean", greybox: bool = True, plots: str | Path | None = None,
              accept: str | Path | None = None, workers: int | None = None,
              cluster: str | None = None, force: bool = False, refit: bool = False,
              station: str | None = None, lot: str | None = None, record: Any = DEFAULT_RECORD,
              on_start: Callable[[int], None] | None = None,
              on_done: Callable[[ModuleResult], None] | None = None) -> BatchSummary:
    """Fit many modules' sweeps, each into ``out/<serial>`` (``tecctl fit LOG LOG ...``), with
    the options of :func:`fit` and one torch thread per fit (the results do not depend on how
    the batch ran). Each result is recorded as it arrives.

    :param workers: local worker processes (None or 1: one after the other, in this process).
    :param cluster: instead of ``workers``: a Dask distributed scheduler (``tcp://host:8786``).
    :param refit: fit again the modules whose standing fit is current (the same sweep content
        and fit settings), which are otherwise skipped; implies ``force``.
    :param on_start: ``on_start(n_modules)`` once every log is checked, before any fit.
    :param on_done: ``on_done(result)`` as each module is fitted, skipped or fails (recorded by
        then): the batch's progress.
    :returns: the :class:`BatchSummary`. A module that cannot be fitted never stops the batch:
        its result says why (``ok`` False, ``error`` one line). Options no fit can use raise
        ConfigError before anything runs.
    """
    from dataclasses import replace

    from tecctl.acceptance import spec_option
    from tecctl.batch import run_batch
    from tecctl.fitting import FitOptions

    if workers is not None and cluster is not None:
        raise ConfigError("--workers and --cluster exclude each other (the cluster has its own)")
    if workers is not None and workers < 1:
        raise ConfigError("--workers must be at least 1")
    options = FitOptions(budget=budget, model=model, seed=seed, max_epochs=max_epochs,
                         lags=lags, u_decimation=u_decimation, greybox=greybox,
                         plots=str(plots) if plots is not None else None, threads=1)
    options.check()
    spec = spec_option(accept)
    options = replace(options, accept=spec.to_dict() if spec is not None else None)
    results = run_batch(list(logs), out, options, workers=workers or 1, cluster=cluster,
                        db_path=_record_path(record), station=station, lot=lot, force=force,
                        refit=refit, on_start=on_start, on_done=on_done)
    return BatchSummary(out=Path(out), results=results, workers=workers, cluster=cluster)


# -- tune ---------------------------------------------------------------------------------------
#: ``progress(trials_done, trials_total, best_cost)`` of the closed-loop gain search
SearchProgress = Callable[[int, int, float], None]


@dataclass
class TuneSummary:
    """What :func:`tune` wrote. ``to_dict()`` is ``tecctl tune --json``."""

    out: Path  # the gains file
    result: TuneResult  # the rule's verified gains (``.searched``: the search's, or None)
    record_run: int | None = None  # its id among the record's tune runs (None: not recorded)

    def to_dict(self) -> dict[str, Any]:
        return {"gains": str(self.out), **self.result.to_dict(),
                "module": self.result.test.get("module"), "record_run": self.record_run}


def tune(driver: DriverSpec | str, out: str | Path, *, method: str = "relay",
         rule: str | None = None, from_log: str | Path | None = None, setpoint: float = 25.0,
         check_step: float = 1.0, check_tries: int = 6, detune: float = 0.7,
         relay_a: float = 0.3, hysteresis_mk: float = 10.0, preroll: float = 60.0,
         search: bool = True, search_evals: int = 150, seed: int = 0, force: bool = False,
         check: bool = True, station: str | None = None, lot: str | None = None,
         record: Any = DEFAULT_RECORD, progress: SearchProgress | None = None,
         phase_progress: Callable[[str, float], None] | None = None,
         say: Say | None = None, period: str | float | None = "auto") -> TuneSummary:
    """Auto-tune a PID on the module and check it in closed loop (``tecctl tune``).

    Identify (a relay or step test through the driver, or a SOPDT from the sweep ``from_log``),
    derive gains by ``rule`` (amigo; simc with ``from_log``), check a ±``check_step`` K step on
    the same driver, detuning by ``detune`` until it settles (VerificationFailed, exit 5, and
    nothing written when no try passes), then search 2-DOF gains in closed loop (``search``).
    The tune run — gains file and hash, the check, the device — is recorded, a failed one too.

    :param progress: ``progress(trials_done, trials_total, best_cost)`` of the gain search.
    :param phase_progress: ``progress(phase, fraction)`` of the test ("pre-roll", "relay test
        1/2", …) and the check ("closed-loop check, try N").
    :param period: the control period of the test, the check and the search: ``"auto"`` (10 ms
        on the simulator; on a board the fastest its link sustains, said to ``say``) or seconds.
        The gains record it (``period_s``): ``control`` runs them at that period only.
    """
    from tecctl.control.autotune import METHODS, RULES
    from tecctl.control.period import choose_driver_period, parse_period
    from tecctl.control.tunepipe import tune_verified
    from tecctl.db import now_iso
    from tecctl.errors import VerificationFailed

    say = say or _stderr
    spec, out = _spec(driver), Path(out)
    if method not in METHODS:
        raise ConfigError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
    rule = rule or ("simc" if from_log is not None else "amigo")
    if rule not in RULES:
        raise ConfigError(f"--rule {rule!r}: choose one of {', '.join(RULES)}")
    if check_tries < 1 or not 0.0 < detune < 1.0 or not check_step != 0.0:
        raise ConfigError("--check-tries must be >= 1, --detune in (0, 1) and --check-step "
                          "non-zero")
    if search and search_evals < 2:
        raise ConfigError("--search-evals must be >= 2 (or pass --no-search)")
    if out.exists() and not force:
        raise ConfigError(f"{out} exists; pass --force to overwrite it")
    model = stats = None
    if from_log is not None:
        from tecctl.control.fromlog import identify_from_log

        model, stats = identify_from_log(Path(from_log), setpoint)
    limits = spec.limits
    if not limits.tc_min_c < setpoint < limits.tc_max_c:
        raise ConfigError(f"--setpoint {setpoint:g} °C is outside the Tc safety window "
                          f"({limits.tc_min_c:g} .. {limits.tc_max_c:g} °C)")
    drv = spec.build(seed=seed)
    requested = None if period is None else parse_period(str(period))
    choice = choose_driver_period(drv, requested, spec.name)
    test_opts: dict[str, float] = {"preroll_s": preroll}
    if method == "relay":
        test_opts.update(relay_a=relay_a, hysteresis_k=1e-3 * hysteresis_mk)
    how = "from-log" if from_log is not None else method
    with _record_db(record) as db:  # fail fast on an unreadable or newer-schema record
        started = now_iso()
        try:
            with drv:
                check_board(drv, skip=not check, say=say)  # (its checks read the current)
                choice.apply(drv)
                if drv.cycle_cost_s() > 0 or requested is not None:
                    say(f"[dim]period {1e3 * choice.period_s:g} ms: {choice.reason}[/]")
                # the module is driven from here on (minutes on a board): say so first
                what = "the closed-loop check" if from_log is not None else f"the {method} test"
                say(f"[dim]tune: {what} on {spec.name} at {setpoint:g} °C (the output is on "
                    f"until it ends)[/]")
                res = tune_verified(drv, method, rule, setpoint, test_opts, model=model,
                                    model_stats=stats, limit_a=float(limits.current_a),
                                    check_step=check_step, check_tries=check_tries,
                                    detune=detune, search=search, search_evals=search_evals,
                                    progress=progress, phase_progress=phase_progress,
                                    dt=choice.period_s)
        except VerificationFailed as exc:  # the module did not tune: the line knows that too
            ver = exc.verification
            _record_tune(db, spec, how, rule, None, None, ver, _describe(drv), station, lot,
                         started, error=str(exc), say=say)
            raise
        res.test["module"] = spec.module
        res.test["period"] = choice.to_dict()
        out.parent.mkdir(parents=True, exist_ok=True)
        res.save(out)
        rid = _record_tune(db, spec, how, rule, out, res, res.verification,
                           res.test.get("device") or {}, station, lot, started, say=say)
    return TuneSummary(out=out, result=res, record_run=rid)


def _describe(drv: Any) -> dict[str, Any]:
    try:
        return dict(drv.describe())
    except Exception:  # a driver that cannot say what it is: the record keeps its name
        return {"driver": getattr(drv, "name", type(drv).__name__)}


def _record_tune(db: CalibrationDB | None, spec: DriverSpec, method: str, rule: str,
                 out: Path | None, res: Any, verification: Any,
                 device: dict[str, Any], station: str | None, lot: str | None, started: str,
                 error: str | None = None, say: Say = _stderr) -> int | None:
    """Record one tune run; its id (None with recording off). A passed tune that cannot be
    recorded fails (DatabaseError: its gains are written but the record does not know them);
    a failed one only warns (its own error is the line)."""
    import sqlite3

    from tecctl.db import file_sha256, record_tune

    if db is None:
        return None
    gains: dict[str, Any] = {}
    if res is not None:
        gains = {"kp": res.kp, "ki": res.ki, "kd": res.kd,
                 "setpoint_weight": res.setpoint_weight,
                 "derivative_tau_s": res.derivative_tau_s}
        found = res.searched
        if found is not None:
            gains["searched"] = {"kp": found.kp, "ki": found.ki, "kd": found.kd,
                                 "setpoint_weight": found.setpoint_weight,
                                 "prefilter_s": found.prefilter_s}
    ver = verification.to_dict() if hasattr(verification, "to_dict") else {}
    try:
        return record_tune(db, serial=spec.module, station=station, lot=lot, method=method,
                           rule=rule, gains_path=out,
                           gains_sha256=None if out is None else file_sha256(out), gains=gains,
                           verification=ver, device=device, passed=error is None,
                           status="ok" if error is None else "failed", error=error,
                           started_at=started)
    except (TecctlError, sqlite3.Error, OSError) as exc:
        if error is not None:
            say(f"[yellow]warning: tune not recorded in the calibration record: {exc}[/]")
            return None
        raise DatabaseError(f"gains written to {out} but not recorded in the calibration "
                            f"record: {exc}") from None


# -- control ------------------------------------------------------------------------------------
#: ``progress(controller, t_s, duration_s, tc_c, current_a)`` of a closed-loop run
ControlProgress = Callable[[str, float, float, float, float], None]


@dataclass
class ControlSummary:
    """What :func:`control` ran. ``rows``: per controller, its metrics (``status`` ok) or why
    it could not run (``status`` failed, ``reason``, ``exit_code``: a ``compare`` keeps going);
    ``results``: the :class:`~tecctl.control.loop.LoopResult` of each row that ran (traces);
    ``to_dict()`` is ``tecctl control --json``."""

    scenario: Any  # tecctl.control.scenarios.Scenario
    driver: str
    module: str | None
    rows: dict[str, dict[str, Any]]
    results: dict[str, Any]
    chosen: dict[str, Any]  # "auto": what -c auto ran and why; "period": the period choice
    resources: Any  # the ControllerResources of the (last) row
    model: FoundModel | None = None  # the model used (given, or found in the record)
    record_run: int | None = None  # its run id in the calibration record (None: not recorded)
    needs_recalibration: bool = False  # the drift monitor raised an alert that stands

    @property
    def exit_code(self) -> int:
        """0; else the worst exit code of the rows that could not run; else 10
        (EXIT_NEEDS_RECALIBRATION) when a drift alert stands."""
        from tecctl.errors import EXIT_NEEDS_RECALIBRATION

        failed = max((int(r["exit_code"]) for r in self.rows.values()
                      if r.get("status") == "failed"), default=0)
        return failed or (EXIT_NEEDS_RECALIBRATION if self.needs_recalibration else 0)

    def to_dict(self) -> dict[str, Any]:
        res = self.resources
        estimator = ({"estimator": res.noise.kwargs()}
                     if res is not None and res.greybox is not None else {})
        return {"scenario": self.scenario.name, "driver": self.driver, "module": self.module,
                "controllers": self.rows, "record_run": self.record_run,
                **self.chosen.get("auto", {}), **self.chosen.get("period", {}), **estimator}


#: controllers whose gains are verified at the run's period (or refused): no design-period warning
VERIFIED_AT_THE_PERIOD = frozenset({"autotuned-pid", "searched-pid", "auto"})


def control(driver: DriverSpec | str, controller: str = "auto", scenario: str = "step", *,
            compare: list[str] | None = None, model: str | Path | None = None,
            force_model: bool = False, estimator: str | None = None,
            meas_noise_mk: float = 2.0, q_dist: float | None = None,
            q_boost: float | None = None, gains: str | Path | None = None,
            supervisor: bool = True, overshoot_mk: float | None = None, period: str = "auto",
            preroll: float = 60.0, seed: int = 0, log: str | Path | None = None,
            force: bool = False, plot: str | Path | None = None, check: bool = True,
            adapt: bool = False, aging: str | None = None, hours: float | None = None,
            station: str | None = None, lot: str | None = None, record: Any = DEFAULT_RECORD,
            progress: ControlProgress | None = None,
            tune_progress: Callable[[str, float], None] | None = None,
            say: Say | None = None) -> ControlSummary:
    """Run a controller in closed loop on one scenario and measure it (``tecctl control``).

    :param controller: auto (mpc on a validated model, else autotuned-pid with ``gains``, else
        the paper's pid), mpc, pid, is-pid, ``<surrogate>+pid`` (arxk+pid, pinn+pid, …),
        ukf+ff+pid, ekf+ff+pid, autotuned-pid, mpc-oracle (sim).
    :param scenario: step, tracking, disturbance, … or a TOML path.
    :param compare: several controllers on the same plant instead of ``controller``.
    :param model: a ``tecctl fit`` model directory; refused when it names another module than
        the driver's unless ``force_model``. Without it, the driver's module's current accepted
        model in the record is used (checked against its recorded hash).
    :param period: ``"auto"`` (10 ms on the simulator; on a board the fastest its link
        sustains) or seconds.
    :param adapt: adapt the controller's closed-form surrogate (arxk/arx hybrids) online (every
        accepted update a model version in the record); the drift monitor runs with or without
        it whenever the module's fitted model is known (:mod:`tecctl.control.watch`).
    :param aging: / ``hours``: sim only, the module ages by this profile / starts aged to these
        operating hours.
    :param progress: ``progress(controller, t_s, duration_s, tc_c, current_a)`` of each run.
    :param tune_progress: ``progress(phase, fraction)`` of the tune that runs first when
        autotuned-pid or searched-pid has no ``gains``: the relay test's phases, each
        closed-loop check ("closed-loop check, try N") and the gain search ("closed-loop gain
        search", the fraction of its trials).
    :returns: the :class:`ControlSummary` (a ``compare`` row that could not run is in
        ``rows`` as failed, ``exit_code`` non-zero; a drift alert that stands:
        ``needs_recalibration``, ``exit_code`` 10); a single controller that cannot run raises.
    """
    from tecctl.control.build import build_controller
    from tecctl.control.period import (
        DESIGN_PERIOD_S,
        choose_driver_period,
        no_verified_controller,
        parse_period,
        pid_covers,
    )
    from tecctl.control.plantcontrols import require_plant_controls
    from tecctl.control.runsetup import check_model_needs, controller_resources
    from tecctl.control.scenarios import load_scenario
    from tecctl.control.watch import finish_watch, prepare_watch
    from tecctl.db import artifact_sha256, try_record
    from tecctl.model_record import model_wanted, resolve_model

    say = say or _stderr
    spec = _spec(driver)
    names = list(compare) if compare else [controller]
    scen = load_scenario(str(scenario))
    cls, module = spec.cls, spec.module
    with _record_db(record) as db:  # fail fast on an unreadable or newer-schema record
        if (aging is not None or hours is not None) and not cls.simulated:
            raise ConfigError("--aging / --hours age a simulated module; sim only")
        if aging is not None:
            from tecctl.plant.aging import get_aging

            try:
                get_aging(aging)
            except ValueError as exc:
                raise ConfigError(f"--aging: {exc}") from None
        aged = {k: v for k, v in (("aging", aging), ("hours", hours)) if v is not None}

        def new_driver() -> Any:
            return spec.build(seed=seed, **aged)

        probe = new_driver()
        require_plant_controls(scen, probe)  # before anything runs or is tuned
        requested = parse_period(period)
        choice = choose_driver_period(probe, requested, spec.name)

        def make_driver() -> Any:  # every driver of the run reads the current as chosen
            return choice.apply(new_driver())

        if overshoot_mk is not None and not overshoot_mk > 5.0:
            raise ConfigError("--overshoot-mk must be > 5 (the MPC keeps 5 mK for model error)")
        found = resolve_model(db, module, Path(model) if model is not None else None,
                              force_model, model_wanted(names, estimator))
        model_dir = found.path if found is not None else None
        if found is not None and found.record_run is not None:
            say(f"[dim]model: {model_dir}, module {module}'s accepted model (fit run "
                f"{found.record_run} in the record)[/]")
        # what the model must provide is known before the board is touched: a missing one is
        # a usage error (exit 2), not a commissioning run first
        check_model_needs(names, model_dir, estimator)
        if "auto" in names and model_dir is None and gains is None and not pid_covers(
                choice.period_s):  # what auto would refuse after the board's check: refused now
            raise no_verified_controller(choice.period_s, "no identified model (--model DIR "
                                         "from `tecctl fit`), no --gains")
        if not cls.simulated and check:  # before anything (a tune included) drives it
            with new_driver() as board:  # its checks read the current every time
                check_board(board, say=say)
        # said once the usage errors and the board's check are behind (stderr's first line
        # is then an error where there is one)
        if probe.cycle_cost_s() > 0 or requested is not None:
            say(f"[dim]period {1e3 * choice.period_s:g} ms: {choice.reason}[/]")
        if choice.period_s > DESIGN_PERIOD_S and not set(names) <= VERIFIED_AT_THE_PERIOD:
            # the controllers are discretised at the period run, but fixed gains chosen at
            # 10 ms lose margin: the paper PID overshoots ~0.7 K on the paper plant at 50 ms
            # (tuned gains are refused at another period than theirs; auto picks only what is
            # verified at the run's)
            say(f"[yellow]warning: running at {1e3 * choice.period_s:g} ms, not the "
                f"{1e3 * DESIGN_PERIOD_S:g} ms the default gains were designed for: tune at "
                f"this period (tecctl tune --period {choice.period_s:g}) before trusting "
                f"them[/]")

        def resources_for(row: list[str]) -> Any:
            res = controller_resources(row, model_dir, estimator, meas_noise_mk, q_dist,
                                       q_boost, Path(gains) if gains is not None else None,
                                       cls.simulated, spec.preset, module, make_driver, say=say,
                                       period_s=choice.period_s, tune_progress=tune_progress)
            res.overshoot_mk = overshoot_mk
            res.dt = choice.period_s  # every controller is built at the period it runs at
            return res

        watch = prepare_watch(db, module, model_dir, adapt, say=say)
        compared = len(names) > 1
        # one row that cannot run (a refused model, a trip) must not cost the others theirs
        resources = None if compared else resources_for(names)
        results: dict[str, Any] = {}
        failed: dict[str, dict[str, Any]] = {}
        chosen: dict[str, Any] = {}
        for name in names:
            try:
                row_res = resources_for([name]) if compared else resources
                resources = row_res
                label, res = _run_row(name, row_res, build_controller, make_driver, scen,
                                      Path(log) if log is not None else None, len(names),
                                      spec, force, preroll, chosen, supervisor, choice,
                                      progress, say, watch)
            except TecctlError as exc:
                if not compared:
                    raise
                failed[name] = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}",
                                "exit_code": exc.exit_code}
                say(f"[yellow]warning: {name}: {exc}[/]")
                continue
            results[label] = res
        rows: dict[str, dict[str, Any]] = {
            n: {"status": "ok", **r.metrics, **r.timing(),
                "timing_warnings": r.timing_warnings(),
                **({"supervisor_events": r.supervisor_events} if supervisor else {})}
            for n, r in results.items()}
        for n, r in rows.items():
            for line in r["timing_warnings"]:
                say(f"[yellow]warning: {n}: {line}[/]")
        chosen["period"] = choice.to_dict()
        rows.update(failed)
        # the drift monitor's and the adaptation's results go into the rows before they are
        # recorded, the model versions, baseline and alert after (pointing at the run)
        alerted = finish_watch(watch, db, module, None, rows)
        rid, why = try_record(db, "control", serial=module, station=station, lot=lot,
                              model_path=model_dir,
                              model_sha256=artifact_sha256(model_dir) if model_dir else None,
                              metrics=rows, details={"scenario": scen.name, "driver": spec.name,
                                                     "controllers": list(rows),
                                                     "log": str(log)})
        if why is not None:
            say(f"[yellow]warning: run not recorded in the calibration record: {why}[/]")
        if rid is not None:
            finish_watch(watch, db, module, rid, None)
    if plot is not None and results:
        from tecctl.control.plots import plot_runs

        plot_runs(results, f"{scen.name} on {spec.name} {module or spec.preset}", Path(plot))
    return ControlSummary(scenario=scen, driver=spec.name, module=module, rows=rows,
                          results=results, chosen=chosen, resources=resources, model=found,
                          record_run=rid, needs_recalibration=alerted)


def _run_row(name: str, resources: Any, build_controller: Any, make_driver: Any, scen: Any,
             log: Path | None, n_rows: int, spec: DriverSpec, force: bool, preroll: float,
             chosen: dict[str, Any], supervise: bool, choice: Any,
             progress: ControlProgress | None, say: Say, watch: Any = None) -> tuple[str, Any]:
    """Build ``name`` and run it once on a fresh driver; returns (label, LoopResult)."""
    from tecctl.control.build import choose_auto
    from tecctl.control.loop import CONTROL_COLUMNS, run_closed_loop
    from tecctl.control.registry import AUTO
    from tecctl.errors import LimitTrip
    from tecctl.log.writer import LogWriter

    cls = spec.cls
    if name == AUTO:
        used, why = choose_auto(resources)
        chosen[AUTO] = {"controller_used": used, "fallback_reason": why}
        if why is not None:
            say(f"[yellow]auto: running {used}, not mpc: {why}[/]")
    ctrl = build_controller(name, resources)
    label = ctrl.name  # with --estimator: NAME+ukf
    if supervise:
        from tecctl.control.base import Gains
        from tecctl.control.supervisor import Supervisor

        tuned = resources.tuning
        safe = None if tuned is None else Gains(tuned.kp, tuned.ki, tuned.kd, tuned.limit_a)
        ctrl = Supervisor(ctrl, safe, safe_name="pid" if tuned is None else "autotuned-pid",
                          disturbance_windows=tuple((d.start, d.start + d.duration)
                                                    for d in scen.disturbances))
    drv = make_driver()
    if watch is not None:  # the drift monitor and --adapt observe every cycle beside it
        from tecctl.control.adaptive import Observed
        from tecctl.control.watch import wrap

        ctrl = wrap(watch, ctrl, drv)
        if isinstance(ctrl, Observed):
            watch.observers[label] = ctrl
    writer = None
    if log is not None:
        path = log / label.replace("+", "_") if n_rows > 1 else log
        writer = LogWriter(path, {
            "kind": "control", "module": spec.module, "driver": spec.name, "controller": label,
            "preset": spec.preset if cls.simulated else None, "scenario": scen.to_dict(),
            "sample_period_s": choice.period_s, "period_reason": choice.reason,
            "link_cycle_cost_ms": 1e3 * choice.cycle_cost_s,
            "current_readback_every": choice.readback_every, "limits": spec.limits.__dict__,
        }, with_truth=cls.simulated, force=force, extra_columns=CONTROL_COLUMNS)
    complete, reason = False, "interrupted"
    try:
        with drv:
            def show(t: float, tc: float, u: float) -> None:
                if progress is not None:
                    progress(label, t, scen.duration, tc, u)

            if writer is not None:
                writer.meta["device"] = drv.describe()
                if name == AUTO:
                    writer.meta.update(chosen[AUTO])
            res = run_closed_loop(drv, ctrl, scen, dt=choice.period_s, writer=writer,
                                  progress=show,
                                  preroll_s=0.0 if cls.simulated else preroll)
        complete, reason = True, "completed"
    except LimitTrip as exc:
        reason = f"limit trip: {exc}"
        raise
    except TecctlError as exc:
        reason = f"{type(exc).__name__}: {exc}"
        raise
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP (tecctl.commands.common)
        reason = _stop_reason(exc)
        raise
    except Exception as exc:  # a bug: keeps its traceback, but the log says what ended it
        reason = f"unexpected {type(exc).__name__}: {exc}"
        raise
    finally:
        events = list(getattr(ctrl, "events", []))
        for ev in events:
            say(f"[yellow]warning: supervisor: {label} -> {ev['to']} at t={ev['t_s']:.2f} s: "
                f"{ev['reason']}[/]")
        if writer is not None:
            if supervise:
                writer.meta["supervisor_events"] = events
            writer.close(complete, reason)
            if not complete:
                say(f"[yellow]{writer.n_samples} samples kept in {writer.path} (marked "
                    f"incomplete)[/]")
    return label, res
