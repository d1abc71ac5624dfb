"""Which samples of a sweep a grey-box fit sees, and how they are batched.

A *segment* is a run prefix; a budget is a fraction of the sweep's samples taken as segments of
runs drawn by a seed, the rest of the runs (a random fraction) held out for validation. A
:class:`Batch` pads a set of segments into arrays of shape (n_steps, n_runs) for the batched free
run.

Where each run's free run starts, and what drives it. On the simulator a run starts at rest at
its first reading (the hidden nodes settled), its readings and commands exactly on the schedule:
the free run starts settled at the first reading and each logged current is held from its row to
the next. A board is neither:

* it cannot put the module at rest, so its run starts where the run before left it, the hidden
  nodes anywhere (:class:`RunTiming`, from the log). Such a run's free run is *warmed up*: it
  starts :data:`WARMUP_S` before it, at a reading of the runs before it (settled there: a guess
  the warm-up forgets; or later, at the start of one that began at rest, of one that did not
  follow directly, or of the first), driven by their logged commands and the time at 0 A
  between runs, unscored, so the segment begins where
  the model itself says the module was. Only the host's commands and times are taken from
  outside the segment; no reading outside it is fitted or scored. A board's first run has nothing
  before it in the log (a line sweep's probe came before it): it starts settled at its first
  reading and its first :data:`BURN_IN_S` are not scored, while that guess decays.
* its reading is taken a moment after the schedule and its command lands a transaction or two
  after the reading (``t_meas_s``, ``t_cmd_s``: at 57,600 baud the current changes ~15 ms into a
  0.1 s row). The free run's grid is then the readings' (the schedule shifted by their median
  lateness) and each step's current is the logged command *averaged over the step* as it was
  really applied: the previous command until the new one landed. (The Joule term sees the mean
  current squared rather than the mean of its square: within a step that differs by
  ``f (1 - f) ΔI²`` for a change ΔI landing a fraction f into it, small beside the Peltier term.)

Runs that were on the schedule and at rest take the logged currents as they are, so a
simulator's log is batched exactly as before these corrections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tecctl.log.loader import RunTiming


@dataclass
class Segment:
    """A contiguous piece of one run: samples ``[0, length)`` of run ``run`` (a run prefix)."""

    run: int
    length: int


@dataclass
class Batch:
    """Padded arrays of a set of segments: ``current[k, r]`` is held over ``t_k -> t_{k+1}``."""

    tc0: np.ndarray  # (n_runs,)
    current: np.ndarray  # (n_steps, n_runs)
    meas: np.ndarray  # (n_steps, n_runs), measured Tc at t_{k+1}
    mask: np.ndarray  # (n_steps, n_runs) bool
    truth: np.ndarray | None = None  # (n_steps, n_runs) simulator Tc, where known

    @property
    def n_points(self) -> int:
        return int(self.mask.sum())


#: the time (s) before a run that did not start at rest that its warm-up replays: several slow
#: time constants of a butterfly package (about 5 s), so the state the run starts from has
#: forgotten where the warm-up itself started
WARMUP_S = 30.0
#: the head of a run with no warm-up that did not start at rest, unscored (s): two slow time
#: constants of plant.md's packages (4.96 s butterfly, 5.46 s paper), chosen from the datasheet
#: sets, not fitted on any module; the true paper plant's free run over a board's first line run
#: (SN9101, a development serial) comes within the noise after about that long
BURN_IN_S = 10.0


def _on_schedule(r: dict[str, np.ndarray]) -> bool:
    t = r["t_s"]
    return all(c not in r or bool(np.all(r[c] == t)) for c in ("t_meas_s", "t_cmd_s"))


def _switches(r: dict[str, np.ndarray], off_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Run ``r``'s input as (times of each command landing, s since its schedule's origin; the
    current from then on), ending with the output off at ``off_s`` (None: its last command)."""
    cmd = r["t_cmd_s"] if "t_cmd_s" in r else r.get("t_meas_s", r["t_s"])
    cmd = np.maximum.accumulate(cmd)  # never earlier than a command before it
    off = cmd[-1] if off_s is None else max(float(off_s), float(cmd[-1]))
    return np.append(cmd, off), np.append(r["i_set_a"], 0.0)


def _grid_mean(times: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """The mean over each grid step of the piecewise-constant input that is 0 before
    ``times[0]`` and ``values[i]`` from ``times[i]`` to ``times[i + 1]`` (0 after the last)."""
    order = np.argsort(times, kind="stable")
    t, v = times[order], values[order]
    area = np.concatenate([[0.0], np.cumsum(v[:-1] * np.diff(t))])
    i = np.searchsorted(t, grid, side="right") - 1
    f = np.where(i >= 0, area[np.clip(i, 0, None)] + v[np.clip(i, 0, None)]
                 * (grid - t[np.clip(i, 0, None)]), 0.0)
    return np.diff(f) / np.diff(grid)


def _lateness(r: dict[str, np.ndarray]) -> float:
    return float(np.median(r["t_meas_s"] - r["t_s"])) if "t_meas_s" in r else 0.0


def column(runs: list[dict[str, np.ndarray]], k: int, length: int,
           starts: list[RunTiming] | None) -> tuple[float, np.ndarray, int, int]:
    """Run ``k``'s first ``length`` samples as one free run: (the temperature it starts settled
    at, the current of each step, how many warm-up steps come before the run's own, how many of
    the run's own first steps are not scored)."""
    r = runs[k]
    st = starts[k] if starts is not None else RunTiming(True)
    if st.at_rest and _on_schedule(r):
        return float(r["tc_c"][0]), r["i_set_a"][:length - 1], 0, 0
    period = float(r["t_s"][1] - r["t_s"][0]) if len(r["t_s"]) > 1 else 0.1
    # the chain of runs the warm-up replays: back over WARMUP_S, to a run at rest, to one that
    # did not follow directly, or to the first
    origin = {k: 0.0}  # each run's schedule origin on run k's
    j, span = k, 0.0
    while starts is not None and not starts[j].at_rest and span < WARMUP_S and j > 0:
        gap = starts[j].gap_s
        if gap is None:
            break
        times, _ = _switches(runs[j - 1], starts[j - 1].off_s)
        origin[j - 1] = origin[j] - gap - times[-1]
        span += float(times[-1])
        j -= 1
    times_all, values_all = [], []
    for i in range(j, k + 1):
        times, values = _switches(runs[i], None if starts is None else starts[i].off_s)
        times_all.append(times + origin[i])
        values_all.append(values)
    times_c, values_c = np.concatenate(times_all), np.concatenate(values_all)
    g0 = _lateness(r)  # run k's readings: the schedule shifted by their median lateness
    tc_start, warm = float(runs[j]["tc_c"][0]), 0
    if j < k:
        # start the warm-up WARMUP_S before the run (settled at the reading there, a guess
        # that the warm-up forgets), or at the chain's first reading if that is later
        t_read = np.concatenate([origin[i] + runs[i]["t_s"] + _lateness(runs[i])
                                 for i in range(j, k)])
        tc_read = np.concatenate([runs[i]["tc_c"] for i in range(j, k)])
        at = min(int(np.searchsorted(t_read, g0 - WARMUP_S - 1e-9)), len(t_read) - 1)
        tc_start, warm = float(tc_read[at]), max(0, round((g0 - t_read[at]) / period))
    grid = g0 + period * np.arange(-warm, length)
    burn = 0 if st.at_rest or j < k else min(round(BURN_IN_S / period), max(0, length - 3))
    return tc_start, _grid_mean(times_c, values_c, grid), warm, burn


def make_batch(runs: list[dict[str, np.ndarray]], segments: list[Segment],
               starts: list[RunTiming] | None = None) -> Batch:
    """The segments as padded arrays; ``starts`` (per run, ``SweepLog.run_starts``; None: every
    run at rest) say which runs are warmed up (module docstring)."""
    cols = [column(runs, s.run, s.length, starts) for s in segments]
    n_steps = max(len(c[1]) for c in cols)
    n = len(segments)
    cur = np.zeros((n_steps, n))
    meas = np.zeros((n_steps, n))
    mask = np.zeros((n_steps, n), dtype=bool)
    has_truth = all("sim_tc_c" in runs[s.run] for s in segments)
    truth = np.zeros((n_steps, n)) if has_truth else None
    tc0 = np.zeros(n)
    for j, s in enumerate(segments):
        r = runs[s.run]
        tc0[j], u, a, burn = cols[j]
        m = s.length - 1
        cur[:len(u), j] = u
        meas[a:a + m, j] = r["tc_c"][1:s.length]
        mask[a + burn:a + m, j] = True
        if truth is not None:
            truth[a:a + m, j] = r["sim_tc_c"][1:s.length]
    return Batch(tc0=tc0, current=cur, meas=meas, mask=mask, truth=truth)


def select_segments(runs: list[dict[str, np.ndarray]], budget: float | None, seed: int,
                    holdout_fraction: float, min_segment_s: float = 30.0, period: float = 0.1,
                    budget_s: float | None = None) -> tuple[list[Segment], list[int]]:
    """Training segments and held-out run indices, reproducible by ``seed``.

    The holdout is a random ``holdout_fraction`` of the runs. Without a budget every other run is
    used whole. With one, ``budget`` x (all samples of the sweep) are taken as run prefixes of equal
    length (at least ``min_segment_s`` each, shorter only if the run is) from training runs in a
    seeded random order. With a time budget ``budget_s`` (s) the training runs are cut where the
    sweep (its runs in order) reaches ``budget_s``: what a sweep stopped then would have given
    (the holdout stays the same runs). ValueError when that leaves no training samples.
    """
    n = len(runs)
    rng = np.random.default_rng(seed)
    order = [int(k) for k in rng.permutation(n)]
    n_hold = min(n - 1, max(1, round(holdout_fraction * n))) if holdout_fraction > 0 else 0
    holdout = sorted(order[:n_hold])
    train = order[n_hold:]
    lengths = {k: len(runs[k]["t_s"]) for k in range(n)}
    if budget_s is not None:
        if budget is not None:
            raise ValueError("a time budget and a fraction budget together")
        cut: list[Segment] = []
        start = 0
        for k in range(n):  # the runs in sweep order
            take = min(lengths[k], round(budget_s / period) - start)
            if k not in holdout and take >= 2:
                cut.append(Segment(k, take))
            start += lengths[k]
        if not cut:
            raise ValueError(f"the first {budget_s:g} s of the sweep hold no training run")
        return cut, holdout
    if budget is None:
        return [Segment(k, lengths[k]) for k in sorted(train)], holdout
    if not 0.0 < budget <= 1.0:
        raise ValueError(f"budget must be in (0, 1], got {budget}")
    total = sum(lengths.values())
    target = max(2, round(budget * total))
    if target >= sum(lengths[k] for k in train):
        return [Segment(k, lengths[k]) for k in sorted(train)], holdout
    min_len = max(2, round(min_segment_s / period))
    n_seg = max(1, min(len(train), target // min_len))
    seg_len = math.ceil(target / n_seg)
    segments: list[Segment] = []
    remaining = target
    for k in train:
        if remaining <= 1:
            break
        take = min(seg_len, lengths[k], remaining)
        if take < 2:
            continue
        segments.append(Segment(k, take))
        remaining -= take
    return segments, holdout
