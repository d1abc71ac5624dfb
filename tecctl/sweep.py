"""Drive an excitation profile through a driver and log every sample (the engine of ``excite``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import TypeVar

from tecctl.clock import Clock
from tecctl.driver import Driver, Sample
from tecctl.errors import LinkTooSlow
from tecctl.log.writer import LogWriter
from tecctl.profiles import Profile, Run

ProgressFn = Callable[[int, Sample, float], None]
R = TypeVar("R")

#: log column -> the :attr:`Sample.extra` key it records: the sink sensor and the TEC voltage
#: readback, where the driver reports them (NaN where not); acceptance's physical checks read them
SENSOR_COLUMNS: dict[str, str] = {"t_sink_c": "t_sink", "v_meas_v": "voltage"}
#: a sweep may take at most this fraction of its profile's samples late (the writer's tolerance,
#: :data:`tecctl.log.writer.LATE_TOLERANCE_PERIODS`), and at least one; one more ends it
#: incomplete
MAX_LATE_FRACTION = 0.02


@dataclass
class SweepResult:
    samples: int
    runs: int
    duration_s: float


# -- steps: a module's loop as a generator, so one loop serves one module or a bus of them -----
#: ``yield SLOT``: wait for this module's next turn on its link (alone on it: at once); the
#: value sent back is the time it acts at
SLOT = "slot"
#: ``t0 = yield START``: the instant the run's first sample is due (alone: now; on a shared bus:
#: this module's next turn)
START = "start"


@dataclass(frozen=True)
class At:
    """``yield At(t)``: wait until ``t`` on the driver's clock (a sample's scheduled instant)."""

    t: float


Step = str | At


def drive(steps: Generator[Step, float, R], clock: Clock) -> R:
    """Run a module's steps alone on its link: :data:`SLOT` and :data:`START` are now, ``At(t)``
    sleeps until ``t`` (:mod:`tecctl.station_sweep` runs several modules' steps on one bus)."""
    try:
        step = next(steps)
        while True:
            if isinstance(step, At):
                clock.sleep_until(step.t)
                step = steps.send(step.t)
            else:
                step = steps.send(clock.now())
    except StopIteration as stop:
        return stop.value


def run_sweep(driver: Driver, profile: Profile, writer: LogWriter,
              progress: ProgressFn | None = None, progress_every: int = 50,
              first_run: int = 0) -> SweepResult:
    """Run every run of ``profile`` on an *open* driver, writing to ``writer``
    (:func:`sweep_steps` alone on the driver's link).

    The caller owns the driver's context (which disables the output on every exit) and closes the
    writer: on an exception the writer still holds every sample taken so far.

    Each row holds the scheduled instant (``t_s``) and when the sample was taken (``t_meas_s``,
    the driver's reading time); one taken later than the writer's tolerance is marked ``late``.
    More late samples than :data:`MAX_LATE_FRACTION` of the profile's raise
    :class:`~tecctl.errors.LinkTooSlow` at once: such a log's time axis is not the plant's.

    ``first_run``: a resumed sweep (``excite --resume``) whose log already holds the runs before
    it. A board starts the next run from wherever it is, as any run does; the simulator first
    replays the skipped runs unlogged (:func:`_replay`), so its module (plant, clock, noise
    stream) is where the uninterrupted sweep's would be and the resumed log is the one that
    sweep writes.
    """
    return drive(sweep_steps(driver, profile, writer, progress, progress_every, first_run),
                 driver.clock)


def sweep_steps(driver: Driver, profile: Profile, writer: LogWriter,
                progress: ProgressFn | None = None, progress_every: int = 50,
                first_run: int = 0) -> Generator[Step, float, SweepResult]:
    """:func:`run_sweep`'s loop as steps (:func:`drive`): each run begins and ends on a turn of
    the module's own (:data:`SLOT`), its samples at the run's start plus whole periods."""
    period = profile.sample_period
    planned = sum(len(run.current) for run in profile.runs)
    # one lost reply is no verdict: its timeout makes the samples until the schedule catches
    # up late, at most ceil(timeout / period) + 1 of them
    max_late = max(math.ceil(driver.timeout / period) + 1, int(MAX_LATE_FRACTION * planned))
    late = 0
    total = 0
    sim_time = 0.0
    last_off: float | None = None  # when the previous run's output went off (the driver's clock)
    for index, run in enumerate(profile.runs):
        if index < first_run:
            if driver.simulated:
                _replay(driver, run, period)
                last_off = driver.command_landed_at  # the module is where the sweep left it
            continue
        yield SLOT
        # whether the run starts at rest (the simulator) or where the last one left the module
        # (a board): the identification's initial state depends on it
        at_rest = bool(driver.start_run(run.initial_tc))
        writer.begin_run({**run.info(), "at_rest": at_rest})
        driver.set_current(0.0)
        driver.enable_output()
        t0 = yield START
        # the time at 0 A since the run before (None: it ran in another session, or none did):
        # what the identification's warm-up of this run replays between the two
        writer.meta["runs"][-1]["gap_s"] = None if last_off is None else round(t0 - last_off, 6)
        for k, amps in enumerate(run.current):
            yield At(t0 + k * period)
            sample = driver.read()
            i_set = driver.set_current(float(amps))
            # t_s is the schedule (the log's fixed-period check and the fit's uniform
            # decimation need it); on a board the read completes a jittered (or, after a
            # retried reply, a timeout-late) moment after it: that is t_meas_s, and a row
            # taken too late is marked so a fit never trains on it unawares
            # a retried current write applied the command late: its row is late as well
            lag = sample.t - t0 - k * period  # < 0: a stale reading (sent before its turn)
            if writer.write(k * period, sample, i_set, t_meas=sample.t - t0,
                            t_cmd=driver.command_landed_at - t0,
                            command_late=driver.command_retried,
                            extra={c: sample.extra[key] for c, key in SENSOR_COLUMNS.items()
                                   if key in sample.extra}):
                late += 1
                if late > max_late:
                    raise LinkTooSlow(
                        f"{late} samples taken more than {writer.late_tolerance_s:g} s "
                        f"{'after' if lag > 0 else 'off'} their schedule (at most {max_late} of "
                        f"{planned} allowed, the last {abs(lag):.3g} s "
                        f"{'late' if lag > 0 else 'stale'}): the link cannot keep the "
                        f"{period:g} s sample period (lost replies or a slow line)")
            total += 1
            if progress is not None and total % progress_every == 0:
                progress(total, sample, i_set)
        yield SLOT
        driver.disable_output()
        last_off = driver.command_landed_at  # the 0 A command: the last current held until then
        writer.meta["runs"][-1]["off_s"] = round(last_off - t0, 6)
        writer.end_run()
        sim_time += run.duration
    return SweepResult(samples=total, runs=len(profile.runs) - first_run, duration_s=sim_time)


def _replay(driver: Driver, run: Run, period: float) -> None:
    """One run driven exactly as :func:`run_sweep`'s loop drives it, nothing logged (keep the
    two in step: tests/test_resume.py compares a resumed log with an uninterrupted one byte for
    byte)."""
    clock = driver.clock
    driver.start_run(run.initial_tc)
    driver.set_current(0.0)
    driver.enable_output()
    t0 = clock.now()
    for k, amps in enumerate(run.current):
        clock.sleep_until(t0 + k * period)
        driver.read()
        driver.set_current(float(amps))
    driver.disable_output()
