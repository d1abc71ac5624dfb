"""A calibration sweep of one simulated module, in process: what ``tecctl excite --driver sim``
writes (the same meta, columns and samples), for the acceptance spec script, bench and tests."""

from __future__ import annotations

from pathlib import Path

from tecctl.log import SweepLog, load_log


def simulated_sweep(preset: str, serial: str | None, out: str | Path, *,
                    defect: str | None = None, profile: str = "calibration-small",
                    current_limit: float = 1.5, duration: float | None = None) -> SweepLog:
    """Sweep module ``serial`` of ``preset`` (broken by ``defect``) with ``profile`` into ``out``
    (overwritten; ``duration`` caps the profile's total, s) and load it back."""
    from tecctl.driver import Limits, get_driver_class
    from tecctl.log.writer import LogWriter
    from tecctl.profiles import load_profile
    from tecctl.sweep import SENSOR_COLUMNS, run_sweep

    prof = load_profile(profile, duration=duration, max_current=current_limit)
    limits = Limits(current_a=current_limit)  # the CLI's default window
    sim = get_driver_class("sim")  # through the registry: the library names no driver module
    drv = sim(preset=preset, module=serial, seed=prof.seed, limits=limits, defect=defect)
    meta = {"kind": "sweep", "module": serial, "driver": "sim", "preset": preset,
            "defect": defect, "profile": prof.name, "profile_source": prof.source,
            "profile_seed": prof.seed, "sample_period_s": prof.sample_period,
            "limits": limits.__dict__}
    writer = LogWriter(out, meta, with_truth=True, force=True,
                       extra_columns=list(SENSOR_COLUMNS))
    complete = False
    try:
        with drv:
            writer.meta["device"] = drv.describe()
            run_sweep(drv, prof, writer)
        complete = True
    finally:
        writer.close(complete, "completed" if complete else "failed")
    return load_log(out)
