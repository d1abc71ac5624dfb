"""Sweep and control logs: a crash-safe writer and a validating loader.

A log is a directory::

    meta.json     self-description (module, driver, preset, profile, period, units, version),
                  rewritten atomically at each run boundary and at the end; ``complete`` is true
                  only after a clean finish, otherwise ``end_reason`` says what stopped it
    samples.csv   one row per sample, appended and flushed as samples arrive

Columns of samples.csv (units in the names; ``sim_*`` columns are simulator truth, present only
when the driver is the simulator, and never used as inputs)::

    run, t_s, tc_c, i_set_a, i_meas_a, [sim_tc_c, sim_tm_c, sim_th_c, sim_q_w, sim_dtc_dt_ks]

``i_set_a`` is the current commanded right after the reading, i.e. held over the next period.
"""

from tecctl.log.loader import SweepLog, load_log
from tecctl.log.writer import LogWriter

__all__ = ["LogWriter", "SweepLog", "load_log"]
