"""The fit pipeline: one module's sweep in, its model artifact(s) and a :class:`FitSummary` out.

``tecctl fit`` (one module) and the batch engine (:mod:`tecctl.batch`: serial, a local spawn
pool, or Dask workers) both call :func:`fit_module`, so a module fits the same way wherever it
runs. The pipeline never prints: what went wrong but did not stop the fit (a grey-box model that
failed to identify or sits at its bounds) comes back in :attr:`FitSummary.warnings`, for the
caller to show once — on a pool or Dask worker nobody reads stderr.

Stages, in order (``progress`` sees these names): ``load`` (the sweep, its dataset and the budget
draw), ``greybox`` (the three-node identification, unless switched off), ``fit <variant>`` per
surrogate, ``accept`` (when a spec is given), ``done``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError, LogError

#: ``TECCTL_GREYBOX_SEARCH=quick``: the grey-box search's narrow candidates only (the test
#: suite's many fits on the library's presets); unset or anything else: the full search
GREYBOX_SEARCH_ENV = "TECCTL_GREYBOX_SEARCH"
MODEL_CHOICES = ("arxk", "arx", "ridge", "pinn", "physfeat", "nn", "both")

#: ``progress(stage, fraction)``: the stage's name (see the module docstring) and how far it is,
#: 0..1. Called from the process that fits, so a worker leaves it None.
FitProgress = Callable[[str, float], None]


@dataclass(frozen=True)
class FitOptions:
    """How to fit a module (everything but where from and where to). JSON-able and picklable,
    so the batch engine ships it to workers as is."""

    budget: str = "3%"  # a percentage of the training pool ("3%") or a sample count ("293")
    model: str = "pinn"  # one of MODEL_CHOICES; "both": pinn and nn into OUT/pinn and OUT/nn
    seed: int = 0  # the budget draw and the weights
    max_epochs: int = 1000
    lags: bool = True
    u_decimation: str = "mean"
    greybox: bool = True  # identify the three-node model (for `tecctl control --estimator`)
    plots: str | None = None  # this module's plot directory; None: no plots
    accept: dict[str, Any] | None = None  # an AcceptanceSpec.to_dict(); None: no acceptance
    threads: int = 1  # torch CPU threads (a batch worker keeps one, for identical results)

    def check(self) -> None:
        """Refuse options no fit can use (one :class:`ConfigError` line)."""
        if self.model not in MODEL_CHOICES:
            raise ConfigError(f"--model {self.model!r}: choose one of {', '.join(MODEL_CHOICES)}")
        if self.max_epochs < 1:
            raise ConfigError("--max-epochs must be at least 1")
        if self.threads < 1:
            raise ConfigError("--threads must be at least 1")

    @property
    def variants(self) -> list[str]:
        return ["pinn", "nn"] if self.model == "both" else [self.model]


@dataclass
class ModelFit:
    """One fitted surrogate: where it was written and how well it does on the validation set."""

    path: str
    variant: str
    features: list[str]
    parameters: int
    budget: dict[str, Any]  # spec, n, pool, fraction, n_fit, n_monitor, n_validation
    epochs: int  # 0 for a closed-form (efficient) variant
    best_epoch: int
    metrics: dict[str, Any]  # mse, rmse_ks, mae_ks, r2, … (tecctl.surrogate.metrics)
    plots: list[str]
    weights_sha256: str | None  # the safetensors file's, as meta.json records it
    tensors_sha256: str  # of the weights' values (stable across safetensors header orders)


@dataclass
class FitSummary:
    """What :func:`fit_module` did. ``to_dict()`` is the JSON of ``tecctl fit --json`` (less the
    record entry the CLI adds) and the ``fit_summary`` :func:`tecctl.acceptance.evaluate` reads."""

    log: str
    out: str
    module: str | None
    seed: int
    lags: bool
    models: dict[str, ModelFit]
    greybox: dict[str, Any] | None  # the identification report (``ok``, RMSE, …); None: skipped
    acceptance: dict[str, Any] | None = None  # tecctl.acceptance.evaluate's entry; None: no spec
    log_sha256: str = ""
    model_sha256: str = ""  # tecctl.db.artifact_sha256 of ``out``
    warnings: list[str] = field(default_factory=list)  # one line each, without "warning: "
    #: where it was recorded ({"db", "run", "serial"}; None: not recorded); :func:`tecctl.api.fit`
    #: sets it, the ``--json`` prints it as "record" beside :meth:`to_dict`
    record: dict[str, Any] | None = None

    @property
    def verdict(self) -> str | None:
        """``pass`` / ``reject`` / ``model-unidentified`` / ``unchecked``
        (:data:`tecctl.acceptance.VERDICTS`), or None when no acceptance spec was evaluated."""
        return None if self.acceptance is None else str(self.acceptance["verdict"])

    @property
    def greybox_ok(self) -> bool:
        return bool(self.greybox and self.greybox.get("ok"))

    def to_dict(self) -> dict[str, Any]:
        return {"log": self.log, "out": self.out, "module": self.module, "seed": self.seed,
                "lags": self.lags, "models": {v: asdict(m) for v, m in self.models.items()},
                "greybox": self.greybox, "acceptance": self.acceptance,
                "log_sha256": self.log_sha256, "model_sha256": self.model_sha256,
                "warnings": list(self.warnings)}


@dataclass
class FitInputs:
    """A loaded sweep, its dataset and the budget it allows: what :func:`load_fit_inputs` checks
    before anything is written (a bad log or budget fails here, ``--out`` untouched)."""

    log: Path
    sweep: Any  # tecctl.log.SweepLog
    dataset: Any  # tecctl.surrogate.features.Dataset
    pool_n: int  # the training pool's size (the 80 % split)
    n_budget: int  # the samples the budget draws from it
    log_sha256: str  # of the sweep as loaded (tecctl.db.sweep_sha256)
    budget_s: float | None = None  # a sweep-time budget's seconds ("120s"); None: rows

    @property
    def budget_fraction(self) -> float:
        return self.n_budget / self.pool_n


def load_fit_inputs(log: str | Path, options: FitOptions) -> FitInputs:
    """Check ``options``, load and validate the sweep at ``log``, build its dataset and parse the
    budget; raises a one-line :class:`~tecctl.errors.TecctlError` when any of them is bad."""
    from tecctl.db import sweep_sha256
    from tecctl.log import load_log
    from tecctl.surrogate.features import (
        build_dataset,
        parse_budget,
        parse_time_budget,
        train_val_split,
    )

    options.check()
    log = Path(log)
    try:  # hashed before loading, so a change while loading shows at the end-of-fit check
        h: str | None = sweep_sha256(log)
    except ConfigError:
        h = None  # not a log: load_log says what is wrong with it
    sweep = load_log(log)
    if (late := sweep.timing_problem()) is not None:
        # the features and the grey-box fit take every row's current as held for exactly one
        # period: a late row's was held longer, so a model would learn the wrong dynamics
        raise LogError(f"{log}: {late}; fit refuses mis-timed rows: re-run the sweep on a "
                       f"link that keeps its period")
    if (frozen := sweep.sensor_problem()) is not None:
        raise LogError(f"{log}: {frozen}; fit refuses a log that does not follow its module: "
                       f"check the sensor's contact and wiring, then re-run the sweep")
    ds = build_dataset(sweep, u_mode=options.u_decimation)
    pool = train_val_split(ds.n)[0]
    pool_times = None if ds.t_sweep is None else ds.t_sweep[pool]
    n_budget = parse_budget(options.budget, len(pool), pool_times)
    return FitInputs(log=log, sweep=sweep, dataset=ds, pool_n=len(pool), n_budget=n_budget,
                     log_sha256=h if h is not None else sweep_sha256(log),
                     budget_s=parse_time_budget(options.budget))


def refuse_nonempty_out(out: str | Path, force: bool, inputs: Sequence[str | Path] = ()) -> None:
    """Refuse an output :func:`tecctl.durable.check_output` refuses: a non-empty one without
    ``force``; even with it the working directory (or an ancestor), one of ``inputs`` (or a
    directory holding one), or a directory holding files tecctl did not write."""
    from tecctl.durable import check_output

    check_output(out, force=force, inputs=inputs)


def fit_module(log: str | Path | FitInputs, out: str | Path, options: FitOptions,
               progress: FitProgress | None = None, *,
               log_sha256: str | None = None) -> FitSummary:
    """Fit one module: load its sweep, fit ``options.variants`` (each into ``out``, or
    ``out/<variant>`` for ``both``), identify the grey-box model, save the artifacts, evaluate
    the acceptance spec; prints nothing.

    :param log: a sweep log directory, or the :class:`FitInputs` already loaded from one (the CLI
        loads first, so a bad sweep or budget is refused before its record checks).
    :param out: the model directory; built in a temporary sibling and swapped in once complete,
        so a failed fit leaves an older one intact (the caller refuses a non-empty one without
        ``--force``: :func:`refuse_nonempty_out`; this refuses the log itself, the working
        directory, and a directory of files tecctl did not write).
    :param progress: ``progress(stage, fraction)`` (see the module docstring), or None.
    :param log_sha256: the sweep's hash as the caller checked it (its record's precheck); a sweep
        that differs by the time it is fitted is refused.
    :raises TecctlError: a bad sweep, budget or option; a sweep that changed under the fit.
    """
    from tecctl.db import artifact_sha256
    from tecctl.durable import check_output, staged_dir

    def stage(name: str, fraction: float) -> None:
        if progress is not None:
            progress(name, fraction)

    stage("load", 0.0)
    inputs = log if isinstance(log, FitInputs) else load_fit_inputs(log, options)
    if log_sha256 and inputs.log_sha256 != log_sha256:
        raise ConfigError(f"sweep {inputs.log} changed between its check and its fit")
    stage("load", 1.0)
    out = Path(out)
    check_output(out, force=True, inputs=[inputs.log])  # never the log, the cwd, or a stranger's
    with staged_dir(out, "model") as new:  # swapped in complete, or the old one left intact
        summary = _fit_into(inputs, new, options, stage)
        summary.model_sha256 = artifact_sha256(new)  # relative names: the same once in place
    summary.out = str(out)
    for m in summary.models.values():  # where each model is once swapped in
        m.path = str(out / Path(m.path).relative_to(new))
    stage("done", 1.0)
    return summary


def _fit_into(inputs: FitInputs, out: Path, options: FitOptions, stage: FitProgress
              ) -> FitSummary:
    """:func:`fit_module`'s work, written into the (staging) directory ``out``."""
    from tecctl.db import sweep_sha256

    warnings: list[str] = []
    greybox, gb_report = None, None
    if options.greybox:
        stage("greybox", 0.0)
        greybox, gb_report = identify_greybox(inputs.sweep, inputs.budget_fraction, options.seed,
                                              warnings, progress=_greybox_progress(stage),
                                              budget_s=inputs.budget_s)
        stage("greybox", 1.0)
    plots = Path(options.plots) if options.plots is not None else None
    models = {v: _fit_variant(inputs, v, out / v if options.model == "both" else out, options,
                              greybox, plots, stage) for v in options.variants}
    summary = FitSummary(log=str(inputs.log), out=str(out),
                         module=inputs.dataset.source.get("module"), seed=options.seed,
                         lags=options.lags, models=models, greybox=gb_report,
                         log_sha256=inputs.log_sha256, warnings=warnings)
    if options.accept is not None:
        from tecctl.acceptance import AcceptanceSpec, evaluate

        stage("accept", 0.0)
        meta = inputs.sweep.meta
        summary.acceptance = evaluate(
            AcceptanceSpec.from_dict(options.accept), summary.to_dict(), out, meta.get("module"),
            meta.get("preset"), step_plot=plots / "step.png" if plots is not None else None,
            sweep=inputs.sweep, progress=lambda _check, f: stage("accept", f))  # its loop
        stage("accept", 1.0)
    if sweep_sha256(inputs.log) != inputs.log_sha256:
        raise ConfigError(f"sweep {inputs.log} changed while it was being fitted")
    return summary


def _fit_variant(inputs: FitInputs, variant: str, dest: Path, options: FitOptions,
                 greybox: dict[str, Any] | None, plots: Path | None,
                 stage: FitProgress) -> ModelFit:
    """Fit one surrogate variant into ``dest`` (its plots into ``plots``, names by variant)."""
    from tecctl.db import tensors_sha256
    from tecctl.surrogate.efficient import EFFICIENT_VARIANTS, fit_and_save

    name = f"fit {variant}"
    stage(name, 0.0)
    ds = inputs.dataset
    if variant in EFFICIENT_VARIANTS:  # closed-form fit, no epochs (tecctl.surrogate.efficient)
        entry = fit_and_save(ds, variant, options.budget, options.seed, options.lags, dest,
                             greybox, plots)
    else:
        from tecctl.surrogate.artifact import save_model
        from tecctl.surrogate.train import TrainConfig, fit_surrogate

        def epochs(epoch: int, total: int, monitor: float, best: float) -> None:
            stage(name, epoch / total)

        res = fit_surrogate(ds, variant, options.budget, seed=options.seed, lags=options.lags,
                            config=TrainConfig(max_epochs=options.max_epochs), progress=epochs,
                            threads=options.threads)
        save_model(res, dest, force=True, greybox=greybox)
        written: list[str] = []
        if plots is not None:
            from tecctl.surrogate.infer import NumpySurrogate
            from tecctl.surrogate.plots import fit_plots

            written = [str(p) for p in fit_plots(res, ds, NumpySurrogate.load(dest), plots)]
        entry = {"path": str(dest), "variant": variant, "features": res.features,
                 "parameters": res.history["parameters"], "budget": res.budget,
                 "epochs": res.history["epochs"], "best_epoch": res.history["best_epoch"],
                 "metrics": res.metrics, "plots": written}
    meta = json.loads((dest / "meta.json").read_text())
    stage(name, 1.0)
    return ModelFit(**entry, weights_sha256=meta.get("weights_sha256"),
                    tensors_sha256=tensors_sha256(dest))


#: where each step of the grey-box search (:func:`tecctl.estimate.search.search`) sits in its
#: progress row: (start, share) of the whole, roughly as long as each takes
_GREYBOX_STEPS = {"screen": (0.0, 0.3), "refine": (0.3, 0.5), "fallback": (0.8, 0.1),
                  "analysis": (0.9, 0.1), "done": (1.0, 0.0)}


def _greybox_progress(stage: FitProgress) -> FitProgress:
    """The search's ``(step, fraction)`` as the fit's one ``greybox`` stage, never going back."""
    shown = [0.0]

    def show(step: str, fraction: float) -> None:
        start, share = _GREYBOX_STEPS.get(step, (shown[0], 0.0))
        shown[0] = max(shown[0], min(0.99, start + share * fraction))
        stage("greybox", shown[0])

    return show


def identify_greybox(sweep: Any, fraction: float, seed: int, warnings: list[str],
                     progress: FitProgress | None = None, budget_s: float | None = None
                     ) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """Identify the three-node grey-box model on ``fraction`` of the sweep, or on its first
    ``budget_s`` seconds (a time budget: ``fraction`` is then ignored): (the artifact's
    ``greybox`` entry, or None when it failed; the report). A failure, or parameters at their
    bounds, is a line appended to ``warnings``, never an error. ``progress(step, fraction)``:
    the identification's search (its step's name and how far it is)."""
    import numpy as np

    from tecctl.estimate.greybox import identify

    t0 = time.perf_counter()
    # the structure search by default; ``quick`` (narrow candidates only) for the test suite
    quick = os.environ.get(GREYBOX_SEARCH_ENV, "").strip().lower() == "quick"
    try:
        res = identify(sweep, budget=None if fraction >= 1.0 or budget_s is not None
                       else fraction, seed=seed, quick=quick, progress=progress,
                       budget_s=budget_s)
    except (ValueError, RuntimeError, FloatingPointError, np.linalg.LinAlgError) as exc:
        warnings.append(f"grey-box identification failed ({exc}); stored none")
        return None, {"ok": False, "error": str(exc)}
    took = time.perf_counter() - t0
    fit, ident = res.fit, res.identifiability
    if not res.validated:
        warnings.append(f"grey-box model NOT validated: {res.validation.get('reason', 'no verdict')}"
                        " (stored, marked not validated; model-based controllers refuse it)")
    if fit.get("at_bounds"):
        warnings.append(f"grey-box parameters at their bounds: {', '.join(fit['at_bounds'])} "
                        "(the sweep may not excite them)")
    report = {
        "ok": res.validated, "validation": res.validation,
        "validation_rmse_mk": res.validation_rmse_mk,
        "validation_rmse_truth_mk": fit.get("validation_rmse_truth_mk"),
        "train_rmse_mk": fit.get("train_rmse_mk"), "fraction_used": res.fraction_used,
        "segments": len(fit.get("segments", [])), "holdout_runs": len(fit.get("holdout_runs", [])),
        "fixed": sorted(ident.get("fixed", {})),
        "regularised": ident.get("regularised", {}).get("weakly_identified", []),
        "prior_sigma_log": ident.get("regularised", {}).get("sigma_log"),
        "unidentifiable_directions": ident.get("all_params", {}).get(
            "unidentifiable_directions", []),
        "at_bounds": fit.get("at_bounds", []), "param_errors": res.param_errors,
        "params": res.params.to_dict(), "fit_time_s": took,
        "structure": res.structure, "search": "quick" if quick else "full",
    }
    return res.to_dict(), report
