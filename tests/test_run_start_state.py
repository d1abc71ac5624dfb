"""A board's sweep is not the simulator's: its runs do not start at rest, and its commands land
a transaction after its readings. The identification carries each run's hidden state over from
the runs before it ("warm-up") and applies each command when it landed (tecctl.estimate.segments).

The checks use the *true* plant of the module (no fit): its free run over a board-like log
follows the measurement at the sensor noise only when the batch does both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tecctl.driver import Limits
from tecctl.estimate.greybox_model import free_run_rmse_mk
from tecctl.estimate.segments import BURN_IN_S, WARMUP_S, Segment, make_batch
from tecctl.log import load_log
from tecctl.log.writer import LogWriter
from tecctl.plant.freerun import choose_substeps
from tecctl.profiles import build_profile
from tecctl.sweep import run_sweep
from tecctl_drivers.sim import SimDriver

# three runs whose currents leave the module far from where the next one starts
PROFILE = {"name": "three-steps", "description": "test", "sample_period": 0.1, "seed": 0,
           "runs": [{"kind": "step", "duration": 20, "levels": [0.0, 0.15], "initial_tc": 25.0},
                    {"kind": "step", "duration": 20, "levels": [-0.15, 0.1], "initial_tc": 27.0},
                    {"kind": "step", "duration": 20, "levels": [0.15, -0.1], "initial_tc": 24.0}]}


class BoardLikeSim(SimDriver):
    """The simulated module behind a board's contract: a run starts wherever the module is."""

    def start_run(self, initial_tc: float | None = None) -> bool:
        return False


class SlowLinkBoard(BoardLikeSim):
    """... over a link: a reading takes 4 ms, and a command lands 12 ms after it is asked for
    and returns 3 ms later (its reply), as MeCom at 57,600 baud roughly does."""

    def _read(self):  # type: ignore[no-untyped-def]
        self.clock.advance(0.004)
        return super()._read()

    def _set_current(self, amps: float) -> None:
        self.clock.advance(0.012)
        super()._set_current(amps)
        self._landed = self.clock.now()
        self.clock.advance(0.003)

    def _command_landing_time(self) -> float:
        return self._landed  # as a serial driver reports it: before the reply came back


def sweep(driver: SimDriver, out: Path) -> None:
    prof = build_profile(dict(PROFILE), "test")
    writer = LogWriter(out, {"kind": "sweep", "module": "SN0007", "driver": driver.name,
                             "sample_period_s": prof.sample_period}, with_truth=True)
    with driver:
        run_sweep(driver, prof, writer)
    writer.close(True, "completed")


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    root = tmp_path_factory.mktemp("runstart")
    limits = Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=80.0)
    out: dict[str, object] = {}
    for name, cls in (("sim", SimDriver), ("board", BoardLikeSim), ("link", SlowLinkBoard)):
        # (the link's board on a 1 ms plant timeline: a reading and a command land at the
        # plant's integration steps, 10 ms by default)
        drv = cls(preset="butterfly", module="SN0007", seed=3, limits=limits,
                  dt=0.001 if cls is SlowLinkBoard else 0.01)
        sweep(drv, root / name)
        out[name] = (load_log(root / name), drv.params, drv.noise_k)
    return out


def test_the_log_records_whether_each_run_started_at_rest(logs: dict) -> None:
    sim, board = logs["sim"][0], logs["board"][0]
    assert [s.at_rest for s in sim.run_starts()] == [True, True, True]
    assert [s.at_rest for s in board.run_starts()] == [False, False, False]
    # and the board's runs really did not start at their initial temperatures
    starts = [float(r["tc_c"][0]) for r in board.runs()]
    assert abs(starts[1] - 27.0) > 0.5 and abs(starts[2] - 24.0) > 0.5


def test_the_true_plant_follows_a_board_log_only_when_its_runs_are_warmed_up(logs: dict) -> None:
    log, params, noise_k = logs["board"]
    runs = log.runs()
    ns = choose_substeps(params, log.period)
    warmed = free_run_rmse_mk(params, runs, [1, 2], log.period, ns, log.run_starts())["measured"]
    settled = free_run_rmse_mk(params, runs, [1, 2], log.period, ns)["measured"]  # the old way
    assert warmed < 2.0 * 1e3 * noise_k, (warmed, noise_k)
    assert settled > 5.0 * warmed, (settled, warmed)
    # on the simulator's own log both ways agree: its runs did start at rest
    slog, sparams, _ = logs["sim"]
    a = free_run_rmse_mk(sparams, slog.runs(), [1, 2], slog.period, ns, slog.run_starts())
    b = free_run_rmse_mk(sparams, slog.runs(), [1, 2], slog.period, ns)
    assert a["measured"] == pytest.approx(b["measured"], rel=1e-12)


def test_a_warmed_up_column_scores_only_its_own_readings(logs: dict) -> None:
    log = logs["board"][0]
    runs = log.runs()
    segs = [Segment(0, 100), Segment(2, 150)]
    batch = make_batch(runs, segs, log.run_starts())
    plain = make_batch(runs, segs)
    # the first run did not start at rest and has nothing before it: its first BURN_IN_S (as
    # much of this 100-sample segment as leaves two readings) are not scored
    burn = min(round(BURN_IN_S / log.period), 100 - 3)
    assert plain.n_points == 99 + 149 and batch.n_points == 99 - burn + 149
    # run 2 is warmed up over the WARMUP_S before it: the last 10.1 s of run 0 (from its
    # reading at 9.8 s), then run 1, whose last current is not held (the next run's first
    # reading is the instant after): their currents, unscored
    w = round(WARMUP_S / log.period)
    col = batch.current[:, 1]
    np.testing.assert_allclose(col[:w], np.concatenate([runs[0]["i_set_a"][98:199],
                                                         runs[1]["i_set_a"][:199]]), atol=1e-12)
    np.testing.assert_allclose(col[w:w + 149], runs[2]["i_set_a"][:149], atol=1e-12)
    assert not batch.mask[:w, 1].any() and batch.mask[w:w + 149, 1].all()
    assert np.array_equal(batch.meas[w:w + 149, 1], runs[2]["tc_c"][1:150])
    assert batch.tc0[1] == runs[0]["tc_c"][98]
    # the first run has nothing before it: it starts at its own first reading
    assert batch.tc0[0] == runs[0]["tc_c"][0]
    assert not batch.mask[:burn, 0].any() and batch.mask[burn:99, 0].all()


def test_commands_are_applied_when_they_landed(logs: dict) -> None:
    """Over the slow link each current lands 12 ms after its reading (t_cmd_s, logged): the true
    plant follows the log at the noise with the logged timing, not with the schedule's."""
    log, params, noise_k = logs["link"]
    runs, starts = log.runs(), log.run_starts()
    lag = np.concatenate([r["t_cmd_s"] - r["t_meas_s"] for r in runs])
    assert np.allclose(lag, 0.012, atol=1.1e-3)  # logged as it landed, not as it returned
    assert starts[0].gap_s is None and all(s.gap_s is not None and s.gap_s > 0 for s in starts[1:])
    ns = choose_substeps(params, log.period)
    timed = free_run_rmse_mk(params, runs, [0, 1, 2], log.period, ns, starts)["measured"]
    untimed_runs = [{k: v for k, v in r.items() if k != "t_cmd_s"} for r in runs]
    untimed = free_run_rmse_mk(params, untimed_runs, [0, 1, 2], log.period, ns,
                               starts)["measured"]
    # within the validation's 3x noise with room to spare (the step's mean current stands in
    # for its two parts: a few mK on the first row after each step of this fast package)
    assert timed < 2.0 * 1e3 * noise_k, (timed, noise_k)
    assert untimed > 1.5 * timed, (untimed, timed)


def test_a_simulator_log_is_batched_exactly_as_before(logs: dict) -> None:
    log = logs["sim"][0]
    runs = log.runs()
    segs = [Segment(k, len(r["t_s"])) for k, r in enumerate(runs)]
    a, b = make_batch(runs, segs, log.run_starts()), make_batch(runs, segs)
    assert np.array_equal(a.current, b.current) and np.array_equal(a.tc0, b.tc0)
    assert np.array_equal(a.current[:199, 1], runs[1]["i_set_a"][:199])
