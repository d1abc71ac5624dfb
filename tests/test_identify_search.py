"""Identification that cannot fail silently: the structure search on sweeps of plants it does not
assume (the foreign families, written independently of tecctl's three-node model), the verdict,
no dependence on the preset name, and the LTI fallback through the consumers' protocol."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tecctl.estimate.greybox import GreyBoxResult, identify
from tecctl.log import load_log
from tecctl.log.loader import SweepLog
from tecctl.plant.statemodel import LtiModel, ThreeNodeModel, lti_from_plant, model_from_dict

pytestmark = pytest.mark.slow

BUDGET = 0.03


@pytest.fixture(scope="session")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SweepLog]:
    """300 s calibration-small sweeps of module SN0101, one per family, made once."""
    root = tmp_path_factory.mktemp("sweeps")
    out: dict[str, SweepLog] = {}
    for preset in ("paper", "butterfly", "four-node", "lagged-sensor", "heavy-mount"):
        path = root / preset
        subprocess.run([sys.executable, "-m", "tecctl", "excite", "--driver", "sim", "--preset",
                        preset, "--profile", "calibration-small", "--duration", "300",
                        "--module", "SN0101", "--out", str(path), "--db", "none"],
                       check=True, capture_output=True)
        out[preset] = load_log(Path(path))
    return out


@pytest.fixture(scope="session")
def fits(sweeps: dict[str, SweepLog]) -> dict[str, GreyBoxResult]:
    return {k: identify(log, budget=BUDGET, seed=0) for k, log in sweeps.items()}


def test_no_ok_beyond_three_times_the_noise(fits: dict[str, GreyBoxResult]) -> None:
    """The goal: every ``ok: true`` has a held-out free-run RMSE within 3x the sensor noise, and
    every not-ok says why in one line."""
    for name, res in fits.items():
        v = res.validation
        assert v["ok"] == (v["free_run_rmse_mk"] <= 3.0 * v["noise_mk"]), name
        assert res.validated == v["ok"]
        if not v["ok"]:
            assert "\n" not in v["reason"] and "> 3 x noise" in v["reason"], name
        # every candidate searched is recorded with its train and held-out error
        rows = res.fit["search"]
        assert len(rows) >= 16
        assert all({"train_rmse_mk", "validation_rmse_mk", "structure"} <= set(r) for r in rows)


def test_search_picks_the_junction_of_each_preset(fits: dict[str, GreyBoxResult]) -> None:
    """The paper preset has the cold junction on the measured node, the butterfly package on its
    ceramic: the search finds each without being told the preset."""
    assert fits["paper"].params.junction == "c"
    assert fits["butterfly"].params.junction == "m"


def test_the_preset_name_changes_nothing(sweeps: dict[str, SweepLog],
                                         fits: dict[str, GreyBoxResult]) -> None:
    log = sweeps["butterfly"]
    for preset in ("no-such-preset", None):
        meta = dict(log.meta)
        if preset is None:
            meta.pop("preset", None)
        else:
            meta["preset"] = preset
        other = identify(SweepLog(path=log.path, meta=meta, data=log.data), budget=BUDGET, seed=0)
        assert other.model == fits["butterfly"].model
        assert other.validation == fits["butterfly"].validation


def test_search_validates_where_the_single_topology_fit_did_not(
        fits: dict[str, GreyBoxResult]) -> None:
    """The single-topology fit this replaced (butterfly prior, ±log 3 bounds) gave 104 mK on this
    lagged-sensor sweep against a 7.2 mK limit (not ok); the search's sensor-lag structure
    brings it within the limit."""
    res = fits["lagged-sensor"]
    assert res.validated, res.validation["reason"]
    assert res.structure.endswith("-lag")


def test_the_serving_model_round_trips_and_reproduces_its_validation(
        sweeps: dict[str, SweepLog], fits: dict[str, GreyBoxResult]) -> None:
    from tecctl.estimate.search import simulate_model
    from tecctl.estimate.segments import Segment, make_batch

    for name in ("four-node", "heavy-mount"):
        res = GreyBoxResult.from_dict(fits[name].to_dict())
        model = res.state_model()
        runs = sweeps[name].runs()
        batch = make_batch(runs, [Segment(k, len(runs[k]["t_s"]))
                                  for k in res.fit["holdout_runs"]], sweeps[name].run_starts())
        sim = simulate_model(model, batch, sweeps[name].period)
        rmse = 1e3 * float(np.sqrt(np.mean((sim[batch.mask] - batch.meas[batch.mask]) ** 2)))
        assert rmse == pytest.approx(res.validation_rmse_mk, rel=1e-9)


def test_lti_model_matches_the_linearised_plant_and_drives_the_mpc() -> None:
    """The fallback's model form: started from a three-node plant linearised at rest, its free
    run follows the plant for small currents, and the MPC plans over it through the protocol."""
    from tecctl.control.mpc import MpcController
    from tecctl.estimate.search import simulate_model
    from tecctl.estimate.segments import Batch
    from tecctl.plant.params import module_params
    from tecctl.plant.states import steady_state

    plant = ThreeNodeModel(module_params("butterfly", "SN0003"))
    t_rest = steady_state(plant.params, 0.0)[0]  # linearised about the free equilibrium
    lti = lti_from_plant(plant, t0=t_rest)
    assert isinstance(lti, LtiModel) and lti.n_states == 3
    assert model_from_dict(lti.to_dict()) == lti
    rng = np.random.default_rng(3)
    cur = np.repeat(rng.uniform(-0.05, 0.05, size=(20, 1)), 30, axis=0)
    batch = Batch(tc0=np.array([t_rest]), current=cur, meas=np.zeros_like(cur),
                  mask=np.ones_like(cur, dtype=bool))
    y_lin = simulate_model(lti, batch, 0.1)
    y_plant = simulate_model(plant, batch, 0.1)
    assert np.ptp(y_plant) > 0.1  # the currents move the plant
    # within 5 % of the excursion over ±50 mA (the linearisation error)
    assert np.max(np.abs(y_lin - y_plant)) < 0.05 * np.ptp(y_plant)

    class Fixed:
        """A stand-in estimator that holds the model's settled state (n states + load)."""

        params = lti

        def __init__(self) -> None:
            self.x = np.array([*lti.start_state(t_rest), 0.0])

        def reset(self, measurement: float, current: float) -> None:
            pass

        def step(self, measurement: float, current: float, dt: float) -> None:
            pass

        def diagnostics(self) -> dict[str, float]:
            return {}

    mpc = MpcController(lti, Fixed(), dt=0.01)  # type: ignore[arg-type]
    u_up = mpc.plan(t_rest + 0.5)
    u_down = mpc.plan(t_rest - 0.5)
    assert u_up[0] > u_down[0]  # positive current heats the cold side, on the LTI model too
