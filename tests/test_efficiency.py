"""The data-efficient surrogates (tecctl.surrogate.efficient): fit, artifact, numpy inference,
the controller interface, the `tecctl fit` default, and a tiny-budget comparison with the NN."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.errors import ConfigError
from tecctl.log import load_log
from tecctl.surrogate.efficient import (
    DEFAULT_VARIANT,
    EFFICIENT_VARIANTS,
    EfficientModel,
    fit_efficient,
    load_efficient,
    save_efficient,
)
from tecctl.surrogate.features import build_dataset
from tecctl.surrogate.infer import load_predictor


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("effsweep") / "SN0001"
    res = CliRunner().invoke(app, ["excite", "--profile", "calibration", "--module", "SN0001",
                                   "--duration", "300", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def dataset(sweep: Path) -> Any:
    return build_dataset(load_log(sweep))


@pytest.mark.parametrize("variant", EFFICIENT_VARIANTS)
def test_fit_save_reload_numpy_equals_training(tmp_path: Path, dataset: Any, variant: str) -> None:
    res = fit_efficient(dataset, variant, "50%", seed=1)
    assert res.metrics["r2"] > 0.99 and np.isfinite(res.metrics["mse"])
    assert res.budget["n_monitor"] == 0 and len(res.budget_idx) == res.budget["n"]
    assert not set(res.budget_idx) & set(res.val_idx)
    out = tmp_path / variant
    save_efficient(res, out)
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "model.safetensors"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["variant"] == variant and meta["target_stencil"] == "central"
    model = load_predictor(out)
    assert isinstance(model, EfficientModel) and model.variant == variant
    cols = {k: v[res.val_idx] for k, v in dataset.cols.items()}
    np.testing.assert_allclose(model.predict(cols)[0], res.train_pred, rtol=0, atol=1e-12)
    rows = np.stack([dataset.cols[k][res.val_idx] for k in
                     ("t", "T", "u", "T_lag1", "u_lag1", "T_lag2", "u_lag2")], axis=-1)
    np.testing.assert_allclose(model.predict_raw(rows), res.train_pred, atol=1e-12)


def test_controller_interface(tmp_path: Path, dataset: Any) -> None:
    from tecctl.control.hybrid import SurrogateRateModel

    res = fit_efficient(dataset, "arxk", "40%", seed=0)
    save_efficient(res, tmp_path / "m")
    p = load_predictor(tmp_path / "m")
    assert p.lag_s == 0.5 and p.u_mode == "mean" and p.meta["variant"] == "arxk"
    u = np.linspace(-1.5, 1.5, 7)
    y = p.dtdt(t=3.0, T=26.0, u=u, T_lag1=25.9, u_lag1=0.2, T_lag2=25.8, u_lag2=0.1)
    assert y.shape == (7,)
    one = [float(p.dtdt(t=3.0, T=26.0, u=v, T_lag1=25.9, u_lag1=0.2, T_lag2=25.8, u_lag2=0.1))
           for v in u]
    np.testing.assert_allclose(y, one, atol=1e-12)
    adapter = SurrogateRateModel(p)
    assert adapter.central and adapter.mean_u and adapter.variant == "arxk"
    with pytest.raises(ConfigError):
        p.dtdt(t=0.0, T=25.0, u=0.0)


def test_corrupt_artifact_is_rejected(tmp_path: Path, dataset: Any) -> None:
    out = tmp_path / "m"
    save_efficient(fit_efficient(dataset, "arxk", "30%", seed=0), out)
    meta = json.loads((out / "meta.json").read_text())
    meta["base"]["regressors"] = meta["base"]["regressors"][:-1]
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="regressors"):
        load_efficient(out)
    save_efficient(fit_efficient(dataset, "arxk", "30%", seed=0), out, force=True)
    raw = bytearray((out / "model.safetensors").read_bytes())
    raw[-1] ^= 0xFF
    (out / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(ConfigError, match="checksum"):
        load_efficient(out)


def test_fit_default_is_arxk(sweep: Path, tmp_path: Path) -> None:
    assert DEFAULT_VARIANT == "arxk"
    out = tmp_path / "model"
    res = CliRunner().invoke(app, ["fit", str(sweep), "--budget", "20%", "--out", str(out),
                                   "--no-greybox", "--json", "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert list(summary["models"]) == ["arxk"]
    m = summary["models"]["arxk"]["metrics"]
    for key in ("mse", "rmse_ks", "mae_ks", "r2", "mean_abs_correction_ks", "physics_r2"):
        assert np.isfinite(m[key])
    assert load_predictor(out).variant == "arxk"
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "correction_arxk.png", "scatter_arxk.png"]
    bad = CliRunner().invoke(app, ["fit", str(sweep), "--out", str(tmp_path / "x"), "--no-lags",
                                   "--no-greybox"])
    assert bad.exit_code != 0 and "lag" in bad.stderr


def test_beats_the_nn_at_a_tiny_budget(dataset: Any) -> None:
    from tecctl.surrogate.train import fit_surrogate

    for seed in (0, 1):
        ours = fit_efficient(dataset, "arxk", "60", seed=seed)
        nn = fit_surrogate(dataset, "nn", "60", seed=seed, threads=1)
        assert ours.metrics["mse"] < 0.5 * nn.metrics["mse"], (ours.metrics, nn.metrics)
        assert ours.metrics["r2"] > 0.99
