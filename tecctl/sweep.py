"""Drive an excitation profile through a driver and log every sample (the engine of ``excite``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tecctl.driver import Driver, Sample
from tecctl.log.writer import LogWriter
from tecctl.profiles import Profile

ProgressFn = Callable[[int, Sample, float], None]

#: log column -> the :attr:`Sample.extra` key it records: the sink sensor and the TEC voltage
#: readback, where the driver reports them (NaN where not); acceptance's physical checks read them
SENSOR_COLUMNS: dict[str, str] = {"t_sink_c": "t_sink", "v_meas_v": "voltage"}


@dataclass
class SweepResult:
    samples: int
    runs: int
    duration_s: float


def run_sweep(driver: Driver, profile: Profile, writer: LogWriter,
              progress: ProgressFn | None = None, progress_every: int = 50) -> SweepResult:
    """Run every run of ``profile`` on an *open* driver, writing to ``writer``.

    The caller owns the driver's context (which disables the output on every exit) and closes the
    writer: on an exception the writer still holds every sample taken so far.
    """
    clock = driver.clock
    period = profile.sample_period
    total = 0
    sim_time = 0.0
    for run in profile.runs:
        driver.start_run(run.initial_tc)
        writer.begin_run(run.info())
        driver.set_current(0.0)
        driver.enable_output()
        t0 = clock.now()
        for k, amps in enumerate(run.current):
            clock.sleep_until(t0 + k * period)
            sample = driver.read()
            i_set = driver.set_current(float(amps))
            # the scheduled instant, as the control loop logs: on a board the read completes
            # a jittered (or, after a retried reply, a timeout-late) moment after it, and the
            # log's fixed-period check (and the fit's uniform decimation) need the schedule
            writer.write(k * period, sample, i_set,
                         extra={c: sample.extra[key] for c, key in SENSOR_COLUMNS.items()
                                if key in sample.extra})
            total += 1
            if progress is not None and total % progress_every == 0:
                progress(total, sample, i_set)
        driver.disable_output()
        writer.end_run()
        sim_time += run.duration
    return SweepResult(samples=total, runs=len(profile.runs), duration_s=sim_time)
