"""The record finds the model: which model directory a ``control`` run of a module uses.

* ``--module SN`` without ``--model``: the module's current accepted model — its standing fit
  in the calibration record (recorded ok, not superseded, verdict pass) — after checking that
  the directory is still there and that its content hash is the one recorded. A missing or
  changed model is one error line: a line never runs a model it did not accept.
* ``--model DIR``: the model's own ``meta.json`` names the module it was fitted on; a model of
  another module is refused unless forced (``--force-model``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError


@dataclass(frozen=True)
class FoundModel:
    """The model a run uses and where it came from (``record``: the fit's run id, or None when
    given by path)."""

    path: Path
    record_run: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "record_run": self.record_run}


def model_modules(model: Path) -> set[str]:
    """The module serials a model directory's ``meta.json`` files name (either layout); empty
    when none names one (a model fitted on a log without a module field)."""
    from tecctl.inputs import read_json
    from tecctl.surrogate.artifact import find_models

    names: set[str] = set()
    for d in find_models(model).values():
        meta = read_json(d / "meta.json", "model metadata")
        if isinstance(meta, dict) and isinstance(meta.get("module"), str):
            names.add(meta["module"])
    return names


def check_model_module(model: Path, module: str | None, force: bool) -> None:
    """Refuse ``model`` when it names a module other than ``module`` (unless ``force``)."""
    if module is None or force:
        return
    names = model_modules(model)
    if names and module not in names:
        raise ConfigError(f"--model {model} was fitted on module {', '.join(sorted(names))}, "
                          f"not {module}; use that module's model (or leave --model out: the "
                          "record has it), or --force-model to run it anyway")


def accepted_model(db: Any, module: str, required: bool = True) -> FoundModel | None:
    """The module's current accepted model in the record ``db`` (a
    :class:`~tecctl.db.CalibrationDB`), checked; None when the module has no standing fit, or
    (unless ``required``: a controller needs it) when that fit was not accepted.

    :raises ConfigError: the standing fit was not accepted (``required``), its model directory
        is gone, or its content no longer matches the hash recorded with it.
    """
    from tecctl.db import artifact_sha256

    fit = db.current_fit(module)
    if fit is None:
        return None
    run, path = fit["id"], fit.get("model_path")
    verdict = (fit.get("details") or {}).get("acceptance_verdict") or fit.get("verdict")
    if verdict != "pass":
        if not required:
            return None
        state = "had no acceptance check" if verdict is None else f"was {verdict}"
        raise ConfigError(f"module {module}: its standing fit (run {run} in {db.path}) {state}; "
                          f"no accepted model to run (give --model {path} to use it anyway)")
    if not path or not Path(path).is_dir():
        raise ConfigError(f"module {module}: the accepted model of run {run} ({path}) is "
                          "missing; restore it or refit the module")
    try:
        now = artifact_sha256(path)
    except ConfigError:
        now = None
    if now != fit.get("model_sha256"):
        raise ConfigError(f"module {module}: the model at {path} does not match the one "
                          f"recorded in run {run} (sha256 {str(fit.get('model_sha256'))[:12]}…, "
                          f"now {str(now)[:12]}…); refit the module, or give --model to run "
                          "it anyway")
    return FoundModel(Path(path), run)


def resolve_model(db: Any, module: str | None, model: Path | None, force: bool,
                  wanted: str = "required") -> FoundModel | None:
    """The model a run of ``module`` uses: ``model`` when given (checked to be that module's
    unless ``force``), else the record's accepted model (None when there is none, or no record
    or module).

    :param wanted: ``required`` (a controller needs a model: a rejected standing fit is an
        error), ``optional`` (``-c auto``: it uses one when accepted) or ``unused`` (no
        controller uses one: the record is not consulted).
    """
    if model is not None:
        check_model_module(model, module, force)
        return FoundModel(model)
    if db is None or module is None or wanted == "unused":
        return None
    return accepted_model(db, module, required=wanted == "required")


def model_wanted(names: list[str], estimator: str | None) -> str:
    """``required`` / ``optional`` / ``unused`` (see :func:`resolve_model`) for the controllers
    ``names`` of one run."""
    from tecctl.control.registry import AUTO, GAINS, ORACLE, requirements

    if requirements([n for n in names if n != AUTO], estimator) - {GAINS, ORACLE}:
        return "required"
    return "optional" if AUTO in names else "unused"
