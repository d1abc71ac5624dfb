"""A calibration sweep of one simulated module, in process: what ``tecctl excite --driver sim``
writes (the same meta, columns and samples), for the acceptance spec script, bench and tests."""

from __future__ import annotations

from pathlib import Path

from tecctl.log import SweepLog, load_log


def simulated_sweep(preset: str, serial: str | None, out: str | Path, *,
                    defect: str | None = None, profile: str = "calibration-small",
                    current_limit: float = 1.5, duration: float | None = None,
                    seed: int | None = None) -> SweepLog:
    """Sweep module ``serial`` of ``preset`` (broken by ``defect``) with ``profile`` into ``out``
    (overwritten; ``duration`` caps the profile's total, s; ``seed`` overrides the profile's) and
    load it back. A designed profile (``line``) is probed and designed on the module first, as
    ``tecctl excite`` does."""
    from tecctl.design import check_design_doc, design_profile, is_designed, run_probe
    from tecctl.driver import Limits, get_driver_class
    from tecctl.log.writer import LogWriter
    from tecctl.profiles import Profile, build_profile, read_profile_doc
    from tecctl.sweep import SENSOR_COLUMNS, run_sweep

    doc, source = read_profile_doc(profile)
    prof: Profile | None = None
    if is_designed(doc):
        check_design_doc(doc, source)
        name, period = str(doc.get("name", Path(source).stem)), float(doc.get("sample_period", 0.1))
        prof_seed = int(doc.get("seed", 0)) if seed is None else seed
    else:
        prof = build_profile(doc, source, seed=seed, duration=duration, max_current=current_limit)
        name, period, prof_seed = prof.name, prof.sample_period, prof.seed
    limits = Limits(current_a=current_limit)  # the CLI's default window
    sim = get_driver_class("sim")  # through the registry: the library names no driver module
    drv = sim(preset=preset, module=serial, seed=prof_seed, limits=limits, defect=defect)
    meta = {"kind": "sweep", "module": serial, "driver": "sim", "preset": preset,
            "defect": defect, "profile": name, "profile_source": source,
            "profile_seed": prof_seed, "sample_period_s": period,
            "limits": limits.__dict__}
    writer = LogWriter(out, meta, with_truth=True, force=True,
                       extra_columns=list(SENSOR_COLUMNS))
    complete = False
    try:
        with drv:
            writer.meta["device"] = drv.describe()
            if prof is None:
                probe = run_probe(drv, current_limit, period)
                writer.meta["probe"] = probe.to_dict()
                prof, writer.meta["design"] = design_profile(doc, source, probe, current_limit,
                                                             seed=prof_seed, duration=duration)
            run_sweep(drv, prof, writer)
        complete = True
    finally:
        writer.close(complete, "completed" if complete else "failed")
    return load_log(out)
