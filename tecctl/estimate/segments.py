"""Which samples of a sweep a grey-box fit sees, and how they are batched.

A *segment* is a run prefix (a run starts settled, so its initial state is known); a budget is a
fraction of the sweep's samples taken as segments of runs drawn by a seed, the rest of the runs
(a random fraction) held out for validation. A :class:`Batch` pads a set of segments into arrays
of shape (n_steps, n_runs) for the batched free run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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


def make_batch(runs: list[dict[str, np.ndarray]], segments: list[Segment]) -> Batch:
    n_steps = max(s.length for s in segments) - 1
    n = len(segments)
    cur = np.zeros((n_steps, n))
    meas = np.zeros((n_steps, n))
    mask = np.zeros((n_steps, n), dtype=bool)
    has_truth = all("sim_tc_c" in runs[s.run] for s in segments)
    truth = np.zeros((n_steps, n)) if has_truth else None
    tc0 = np.zeros(n)
    for j, s in enumerate(segments):
        r = runs[s.run]
        m = s.length - 1
        tc0[j] = r["tc_c"][0]
        cur[:m, j] = r["i_set_a"][:m]
        meas[:m, j] = r["tc_c"][1:s.length]
        mask[:m, j] = True
        if truth is not None:
            truth[:m, j] = r["sim_tc_c"][1:s.length]
    return Batch(tc0=tc0, current=cur, meas=meas, mask=mask, truth=truth)


def select_segments(runs: list[dict[str, np.ndarray]], budget: float | None, seed: int,
                    holdout_fraction: float, min_segment_s: float = 30.0, period: float = 0.1
                    ) -> tuple[list[Segment], list[int]]:
    """Training segments and held-out run indices, reproducible by ``seed``.

    The holdout is a random ``holdout_fraction`` of the runs. Without a budget every other run is
    used whole. With one, ``budget`` x (all samples of the sweep) are taken as run prefixes of equal
    length (at least ``min_segment_s`` each, shorter only if the run is) from training runs in a
    seeded random order.
    """
    n = len(runs)
    rng = np.random.default_rng(seed)
    order = [int(k) for k in rng.permutation(n)]
    n_hold = min(n - 1, max(1, round(holdout_fraction * n))) if holdout_fraction > 0 else 0
    holdout = sorted(order[:n_hold])
    train = order[n_hold:]
    lengths = {k: len(runs[k]["t_s"]) for k in range(n)}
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
