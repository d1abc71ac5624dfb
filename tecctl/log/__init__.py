"""Sweep and control logs: a crash-safe writer and a validating loader.

A log is a directory::

    meta.json     self-description (module, driver, preset, profile, period, units, version),
                  rewritten atomically at each run boundary and at the end; ``complete`` is true
                  only after a clean finish, otherwise ``end_reason`` says what stopped it
    samples.csv   one row per sample, appended and flushed as samples arrive

Columns of samples.csv (units in the names; ``sim_*`` columns are simulator truth, present only
when the driver is the simulator, and never used as inputs)::

    run, t_s, tc_c, i_set_a, i_meas_a, t_meas_s, late, [sim_tc_c, sim_tm_c, sim_th_c, sim_q_w,
    sim_dtc_dt_ks]

``i_set_a`` is the current commanded right after the reading, i.e. held over the next period.
``t_s`` is the scheduled instant, ``t_meas_s`` when the sample was taken, ``late`` 1 where that
was more than ``late_tolerance_s`` (meta.json; 0.2 periods, at least 20 ms) off the schedule (after
it, or before it: a stale status a board sent earlier, reused while no fresh one came): ``fit`` refuses a
log with late rows, or where the row's current write had to be retried (the command was applied
late). Logs written before these two columns existed lack them. A control log adds
``i_measured``: 0 where the cycle skipped the current readback (a slow link's sparse readback,
:mod:`tecctl.control.period`) and ``i_meas_a`` holds the command held since the previous cycle.
"""

from tecctl.log.loader import SweepLog, load_log
from tecctl.log.writer import LogWriter

__all__ = ["LogWriter", "SweepLog", "load_log"]
