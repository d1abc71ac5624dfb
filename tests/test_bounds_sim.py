"""The simulation-only settling reference (tecctl.control.bounds_sim) and the plants'
snapshot/restore it branches with."""

from __future__ import annotations

import math

import pytest

from tecctl.control.bounds import settling_bracket
from tecctl.control.bounds_sim import replay, settle_and_overshoot, step_reference
from tecctl.plant.factory import make_plant
from tecctl.plant.params import module_params


@pytest.mark.parametrize("preset", ["paper", "lagged-sensor", "four-node"])
def test_restore_replays_bit_identically(preset: str) -> None:
    """Stepping on from a restored snapshot gives the very numbers of the first pass (the
    lagged sensor's delay line and the disturbances included), and the snapshot is not moved
    by the steps after it."""
    plant = make_plant(preset, "SN0003")
    plant.settle(25.0)
    plant.step(0.7, 0.3)
    snap = plant.snapshot()
    first = []
    for k in range(40):
        plant.step(1.2 if k < 20 else -0.4)
        first.append((plant.measured_tc(), plant.truth(0.3)["tc"]))
    plant.q_laser, plant.t_amb = 0.5, 30.0  # changed after the snapshot: restored too
    plant.restore(snap)
    again = []
    for k in range(40):
        plant.step(1.2 if k < 20 else -0.4)
        again.append((plant.measured_tc(), plant.truth(0.3)["tc"]))
    assert again == first
    plant.restore(snap)  # a snapshot stays usable after a restore
    plant.step(1.2)
    assert (plant.measured_tc(), plant.truth(0.3)["tc"]) == first[0]


@pytest.mark.parametrize("preset", ["paper", "butterfly"])
def test_reference_against_the_certified_bracket(preset: str) -> None:
    """On tecctl's own presets the simulation-only reference must agree with bounds.py's
    certified bracket where they must: the same full-current first entry (``reach_s`` is the
    bracket's lower end), and an achievable settling no earlier than that lower bound. Where the
    certified dead-beat law meets the overshoot limit by itself (paper: it holds T_c on r with
    no overshoot) the reference finds that optimum exactly."""
    ref = step_reference(make_plant(preset, "SN0001"), 25.0, 27.0)
    br = settling_bracket(module_params(preset, "SN0001"), 25.0, 27.0)
    assert ref.found
    assert ref.reach_s == pytest.approx(br["lower_s"], abs=0.011)
    assert ref.settling_s >= br["lower_s"] - 1e-9
    assert ref.overshoot_k <= 0.020
    if preset == "paper":
        assert br["upper_s"] == pytest.approx(br["lower_s"])
        assert ref.settling_s == pytest.approx(br["upper_s"], abs=0.011)
    else:  # the bracket is loose on butterfly; the reference is within the tail the LP saw
        assert ref.settling_s < 2.0


@pytest.mark.parametrize("family", ["four-node", "heavy-mount"])
def test_reference_replays_on_a_fresh_plant(family: str) -> None:
    """What step_reference reports (settling, overshoot) is what its current schedule does on a
    fresh plant simulated straight through, without a snapshot: the search's branching is
    exact. The reference settles and respects the overshoot limit on foreign families."""
    ref = step_reference(make_plant(family, "SN0002"), 25.0, 27.0, horizon_s=30.0)
    assert ref.found, ref.notes
    errs, currents = replay(make_plant(family, "SN0002"), ref)
    settle, over = settle_and_overshoot(errs, ref.period_s)
    assert settle == pytest.approx(ref.settling_s, abs=1e-9)
    assert over == pytest.approx(ref.overshoot_k, abs=1e-12)
    assert over <= 0.020
    assert all(abs(u) <= 1.5 for u in currents)
    assert ref.reach_s <= ref.settling_s
    # the band is held to the end of the horizon
    assert all(abs(e) <= 0.010 for e in errs[round(ref.settling_s / ref.period_s):])


def test_reference_refuses_a_null_change() -> None:
    with pytest.raises(ValueError):
        step_reference(make_plant("paper"), 25.0, 25.0)


def test_downward_step_uses_cooling_current() -> None:
    ref = step_reference(make_plant("paper", "SN0001"), 27.0, 24.0, horizon_s=20.0)
    assert ref.found and ref.u_first == -1.5 and not math.isnan(ref.reach_s)
