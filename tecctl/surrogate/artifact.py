"""The model artifact: a directory with ``model.safetensors`` (the correction net's float32
weights) and ``meta.json`` (everything else). Loading reads the safetensors with its numpy reader
and the JSON; nothing is ever unpickled.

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

Layout of ``tecctl fit --model both --out DIR``: ``DIR/pinn/`` and ``DIR/nn/``, each a model
directory as above. :func:`find_models` resolves either layout to ``{variant: directory}``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from tecctl import __version__
from tecctl.errors import ConfigError
from tecctl.surrogate.features import DECIMATE, VARIANTS, feature_names

FORMAT = "tecctl-surrogate/1"
WEIGHTS = "model.safetensors"
META = "meta.json"
LAYERS = ("inp", "b1a", "b1b", "b2a", "b2b", "mid", "out")
WEIGHT_KEYS = tuple(f"{layer}.{kind}" for layer in LAYERS for kind in ("weight", "bias"))


def _compatible(version: str) -> bool:
    """Same major.minor as this tecctl (0.x minor releases may change the format)."""
    return str(version).split(".")[:2] == __version__.split(".")[:2]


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


def build_meta(result: Any, weights_sha: str) -> dict[str, Any]:
    from tecctl.surrogate.train import config_dict

    h = result.history
    return {
        "format": FORMAT,
        "tecctl_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "module": result.data.get("module"),
        "variant": result.variant,
        "features": list(result.features),
        "lags": bool(result.lags),
        "lag_s": float(result.lag_s),
        "decimate": DECIMATE,
        "u_mode": result.data.get("u_mode", "mean"),
        "t_amb": float(result.t_amb),
        "normalisation": result.normaliser.to_dict(),
        "physics": result.physics.to_dict() if result.physics is not None else None,
        "physics_only": result.physics_only.to_dict(),
        "architecture": {"hidden": [128, 128, 128, 64], "activation": "tanh",
                         "residual": "two blocks of two 128x128 layers", "d_in": len(result.features),
                         "parameters": h["parameters"], "layers": list(LAYERS),
                         "output": "base(T,u) + g(x)" if result.physics is not None else "g(x)"},
        "training": {"seed": result.seed, "config": config_dict(result.config),
                     "lambda_corr": h["lambda_corr"], "epochs": h["epochs"],
                     "best_epoch": h["best_epoch"], "best_monitor_loss": h["best_monitor_loss"],
                     "final_lr": h["final_lr"], "stopped_early": h["stopped_early"]},
        "budget": result.budget,
        "data": result.data,
        "metrics": result.metrics,
        "weights": WEIGHTS,
        "weights_sha256": weights_sha,
    }


def save_model(result: Any, out: str | Path, force: bool = False,
               greybox: dict[str, Any] | None = None) -> Path:
    """Write one fitted model (a :class:`~tecctl.surrogate.train.FitResult`) to ``out``, with the
    grey-box entry ``greybox`` (a ``GreyBoxResult.to_dict()``, or None)."""
    from safetensors.numpy import save_file

    from tecctl.surrogate.models import state_arrays

    p = Path(out)
    prepare_out(p, force)
    arrays = state_arrays(result.model.net)
    save_file(arrays, str(p / WEIGHTS), metadata={"format": FORMAT, "variant": result.variant})
    sha = hashlib.sha256((p / WEIGHTS).read_bytes()).hexdigest()
    meta = build_meta(result, sha)
    meta["greybox"] = greybox
    tmp = p / (META + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    os.replace(tmp, p / META)
    return p


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@dataclass
class Artifact:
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
    try:
        meta = json.loads((p / META).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p / META}: malformed JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ConfigError(f"{p}: unknown model format {got!r} (this tecctl reads {FORMAT})")
    if not _compatible(str(meta.get("tecctl_version", ""))):
        raise ConfigError(f"{p}: model written by tecctl {meta.get('tecctl_version')}, this is "
                          f"{__version__}; refit it with `tecctl fit`")
    return p, meta


def read_weights(p: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """The safetensors arrays of model directory ``p`` (numpy reader: never unpickles), checked
    against the checksum in its meta."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    raw = (p / WEIGHTS).read_bytes()
    if meta.get("weights_sha256") and hashlib.sha256(raw).hexdigest() != meta["weights_sha256"]:
        raise ConfigError(f"{p / WEIGHTS}: weights do not match the checksum in {META}")
    try:
        return dict(load_file(str(p / WEIGHTS)))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ConfigError(f"{p / WEIGHTS}: unreadable safetensors ({exc})") from None


def load_model(path: str | Path, expect_features: list[str] | None = None) -> Artifact:
    """Read and validate a model directory; any mismatch is a one-line :class:`ConfigError`."""
    p, meta = read_meta(path)
    variant = meta.get("variant")
    if variant not in VARIANTS:
        raise ConfigError(f"{p}: unknown model variant {variant!r}")
    feats = meta.get("features")
    if feats != feature_names(variant, bool(meta.get("lags", True))):
        raise ConfigError(f"{p}: features {feats} are not what this tecctl computes for a "
                          f"{variant} model; refit it")
    if expect_features is not None and list(expect_features) != feats:
        raise ConfigError(f"{p}: model features {feats} do not match the expected "
                          f"{list(expect_features)}")
    if (variant == "pinn") != (meta.get("physics") is not None):
        raise ConfigError(f"{p}: a {variant} model {'needs' if variant == 'pinn' else 'has no'} "
                          "one-node physics parameters")
    arrays = read_weights(p, meta)
    if set(arrays) != set(WEIGHT_KEYS):
        raise ConfigError(f"{p / WEIGHTS}: unexpected tensors {sorted(arrays)}")
    if arrays["inp.weight"].shape != (128, len(feats)):
        raise ConfigError(f"{p / WEIGHTS}: input layer {arrays['inp.weight'].shape} does not take "
                          f"{len(feats)} features")
    norm = meta.get("normalisation") or {}
    if norm.get("names") != feats or len(norm.get("mean", [])) != len(feats):
        raise ConfigError(f"{p / META}: normalisation statistics do not match the features")
    return Artifact(path=p, meta=meta, arrays=arrays)


def find_models(path: str | Path) -> dict[str, Path]:
    """``{variant: model dir}`` for a model directory or a ``--model both`` directory."""
    p = Path(path)
    if (p / META).is_file():
        return {str(json.loads((p / META).read_text()).get("variant")): p}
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
