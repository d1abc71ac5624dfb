"""The model artifact: a directory with ``model.safetensors`` (the correction net's float32
weights, or a closed-form model's float64 arrays) and ``meta.json`` (everything else). Loading
reads the safetensors with its numpy reader and the JSON; nothing is ever unpickled.

``meta.json`` holds: format, tecctl version, module, variant, feature list, lag Δ and decimation,
ambient temperature, z-score statistics, the frozen one-node parameters (PINN; null otherwise) and
the one-node fit of the same budget used for the physics-only R², the architecture and parameter
count, training configuration / seed / history summary, the budget (spec, rows, pool, fit and
monitor rows), the source log and the sha256 of the rows the fit learned from, the validation
metrics, and the sha256 of the weights file.

``meta.json`` also holds ``greybox``: the three-node model identified from the same sweep
(:meth:`tecctl.estimate.greybox.GreyBoxResult.to_dict`: parameters, free-run validation RMSE,
fraction used, identifiability report, parameter errors on sim), or null after
``--no-greybox``. It is identified once per ``tecctl fit`` and the same entry is written into
every model directory the fit writes, so each directory stays self-contained (copy one, keep its
estimator model). :func:`load_greybox` reads it from either layout.

Every model kind (the torch PINN / PhysFeat / NN and the closed-form ``arxk`` / ``arx`` /
``ridge``) is written by :func:`save_model` and read by :func:`load_artifact`, which refuses a
degenerate directory with one line (:mod:`.validate`: non-finite tensors or statistics, zero
or negative std, shapes that do not match :mod:`.schema`). Files are written durably and
deterministically (:mod:`.files`: a temporary file in the same directory, fsync, rename; the
safetensors header in one canonical order). numpy + safetensors only: nothing imports torch.

Layout of ``tecctl fit --model both --out DIR``: ``DIR/pinn/`` and ``DIR/nn/``, each a model
directory as above. :func:`find_models` resolves either layout to ``{variant: directory}``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from tecctl import __version__
from tecctl.durable import atomic_write_bytes as write_durable
from tecctl.errors import ConfigError
from tecctl.surrogate.features import VARIANTS, feature_names
from tecctl.surrogate.files import safetensors_bytes
from tecctl.surrogate.schema import (
    BASE_FEATURES,
    EFFICIENT_VARIANTS,
    FORMAT,
    LAYERS,
    META,
    META_COMMON,
    META_EFFICIENT,
    META_IDENTITY,
    META_PAPER,
    WEIGHT_KEYS,
    WEIGHTS,
)
from tecctl.surrogate.validate import check_common, check_efficient, check_finite, check_paper

__all__ = ["FORMAT", "LAYERS", "META", "WEIGHTS", "WEIGHT_KEYS", "Artifact", "find_models",
           "is_efficient_dir", "json_default", "load_artifact", "load_greybox", "load_model",
           "prepare_out", "read_meta", "read_weights", "save_model", "write_durable"]


class Fitted(Protocol):
    """What :func:`save_model` needs of a fit (``train.FitResult``, ``EfficientFitResult``)."""

    def weight_arrays(self) -> dict[str, np.ndarray]: ...

    def artifact_meta(self) -> dict[str, Any]: ...


def _compatible(version: str) -> bool:
    """Same major.minor as this tecctl (0.x minor releases may change the format)."""
    return str(version).split(".")[:2] == __version__.split(".")[:2]


def json_default(o: Any) -> Any:
    """``json.dumps`` fallback for numpy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


_json_default = json_default  # the old private name, for importers of this module


def prepare_out(out: Path, force: bool) -> None:
    """Refuse an existing non-empty ``out`` unless ``force`` (then clear it)."""
    if out.exists():
        if not out.is_dir():
            raise ConfigError(f"output {out} exists and is not a directory")
        if any(out.iterdir()):
            if not force:
                raise ConfigError(f"output {out} exists and is not empty (use --force to overwrite)")
            shutil.rmtree(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot write to {out}: {exc.strerror or exc}") from None


def save_model(result: Fitted, out: str | Path, force: bool = False,
               greybox: dict[str, Any] | None = None) -> Path:
    """Write one fitted model of any kind to directory ``out``, with the grey-box entry
    ``greybox`` (a ``GreyBoxResult.to_dict()``, or None). Returns ``out``."""
    p = Path(out)
    prepare_out(p, force)
    body = result.artifact_meta()
    raw = safetensors_bytes(result.weight_arrays(), {"format": FORMAT, "variant": body["variant"]})
    write_durable(p / WEIGHTS, raw)
    meta = {"format": FORMAT, "tecctl_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"), **body,
            "weights": WEIGHTS, "weights_sha256": hashlib.sha256(raw).hexdigest(),
            "greybox": greybox}
    write_durable(p / META, (json.dumps(meta, indent=2, default=json_default) + "\n").encode())
    return p


@dataclass
class Artifact:
    """A loaded, validated model directory: its ``meta.json`` and its tensors by name."""

    path: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def variant(self) -> str:
        return str(self.meta["variant"])

    @property
    def features(self) -> list[str]:
        return list(self.meta["features"])


def read_meta(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The model directory and its validated ``meta.json`` (format and version checked), shared
    by every model kind; any problem is a one-line :class:`ConfigError`."""
    p = Path(path)
    if p.is_file() and p.name in (META, WEIGHTS):
        p = p.parent
    if not (p / META).is_file() or not (p / WEIGHTS).is_file():
        raise ConfigError(f"{p}: not a tecctl model (needs {META} and {WEIGHTS})")
    from tecctl.inputs import read_json

    meta = read_json(p / META, "model metadata")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ConfigError(f"{p}: unknown model format {got!r} (this tecctl reads {FORMAT})")
    if not _compatible(str(meta.get("tecctl_version", ""))):
        raise ConfigError(f"{p}: model written by tecctl {meta.get('tecctl_version')}, this is "
                          f"{__version__}; refit it with `tecctl fit`")
    from tecctl.inputs.documents import ModelMetaDoc
    from tecctl.inputs.schema import validate

    validate(ModelMetaDoc, meta, str(p / META))  # identity keys: text, greybox a table
    return p, meta


def read_weights(p: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """The safetensors arrays of model directory ``p`` (numpy reader: never unpickles), checked
    against the checksum in its meta and for non-finite values."""
    from safetensors import SafetensorError
    from safetensors.numpy import load

    raw = (p / WEIGHTS).read_bytes()
    if meta.get("weights_sha256") and hashlib.sha256(raw).hexdigest() != meta["weights_sha256"]:
        raise ConfigError(f"{p / WEIGHTS}: weights do not match the checksum in {META}")
    try:
        arrays = dict(load(raw))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ConfigError(f"{p / WEIGHTS}: unreadable safetensors ({exc})") from None
    check_finite(p / WEIGHTS, arrays)
    return arrays


def load_artifact(path: str | Path, expect_features: list[str] | None = None,
                  kinds: tuple[str, ...] = (*VARIANTS, *EFFICIENT_VARIANTS)) -> Artifact:
    """Read and validate a model directory of one of the variants ``kinds``; any mismatch or
    degenerate content is a one-line :class:`ConfigError`."""
    p, meta = read_meta(path)
    variant = meta.get("variant")
    if variant not in kinds:
        known = variant in VARIANTS or variant in EFFICIENT_VARIANTS
        raise ConfigError(f"{p}: {'a' if known else 'unknown'} model variant {variant!r}"
                          f"{' is not one of ' + ', '.join(kinds) if known else ''}")
    paper = variant in VARIANTS
    missing = [k for k in (*META_IDENTITY, *META_COMMON, *(META_PAPER if paper else
                                                            META_EFFICIENT)) if k not in meta]
    if missing:
        raise ConfigError(f"{p / META}: missing keys {', '.join(missing)}; refit it")
    feats = meta.get("features")
    if paper and feats != feature_names(variant, bool(meta.get("lags", True))):
        raise ConfigError(f"{p}: features {feats} are not what this tecctl computes for a "
                          f"{variant} model; refit it")
    if not paper and (meta.get("base") or {}).get("regressors") != BASE_FEATURES[variant]:
        raise ConfigError(f"{p}: regressors {(meta.get('base') or {}).get('regressors')} are not "
                          f"what this tecctl computes for a {variant} model; refit it")
    if expect_features is not None and list(expect_features) != feats:
        raise ConfigError(f"{p}: model features {feats} do not match the expected "
                          f"{list(expect_features)}")
    if (variant == "pinn") != (meta.get("physics") is not None):
        raise ConfigError(f"{p}: a {variant} model {'needs' if variant == 'pinn' else 'has no'} "
                          "one-node physics parameters")
    check_common(p / META, meta)
    arrays = read_weights(p, meta)
    (check_paper if paper else check_efficient)(p, meta, arrays)
    return Artifact(path=p, meta=meta, arrays=arrays)


def load_model(path: str | Path, expect_features: list[str] | None = None) -> Artifact:
    """A validated model directory of one of the paper's variants (pinn / physfeat / nn)."""
    return load_artifact(path, expect_features, kinds=VARIANTS)


def is_efficient_dir(path: str | Path) -> bool:
    """Whether ``path`` holds a closed-form (arxk / arx / ridge) model directory."""
    try:
        return json.loads((Path(path) / META).read_text()).get("variant") in EFFICIENT_VARIANTS
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return False


def find_models(path: str | Path) -> dict[str, Path]:
    """``{variant: model dir}`` for a model directory or a ``--model both`` directory."""
    p = Path(path)
    if (p / META).is_file():
        from tecctl.inputs import read_json

        meta = read_json(p / META, "model metadata")
        return {str(meta.get("variant") if isinstance(meta, dict) else None): p}
    found = {v: p / v for v in VARIANTS if (p / v / META).is_file()}
    if not found:
        raise ConfigError(f"{p}: no tecctl model here (neither {META} nor pinn/, physfeat/, nn/)")
    return found


def load_greybox(model_dir: str | Path) -> Any:
    """The identified three-node model (a :class:`~tecctl.estimate.greybox.GreyBoxResult`) stored
    by ``tecctl fit`` in a model directory or a ``--model both`` directory (the PINN's entry
    first); a directory without one is a one-line :class:`ConfigError`."""
    from tecctl.estimate.greybox import GreyBoxResult

    p = Path(model_dir)
    found = find_models(p)
    for variant in ("pinn", "nn", *sorted(found)):
        if variant not in found:
            continue
        meta_path = found[variant] / META
        try:
            entry = json.loads(meta_path.read_text()).get("greybox")
        except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError) as exc:
            raise ConfigError(f"{meta_path}: unreadable ({exc})") from None
        if entry is None:
            continue
        try:
            return GreyBoxResult.from_dict(entry)
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{meta_path}: malformed greybox entry ({exc})") from None
    raise ConfigError(f"{p}: no identified three-node model (greybox) in this model directory; "
                      "refit with `tecctl fit` without --no-greybox")
