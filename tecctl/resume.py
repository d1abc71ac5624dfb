"""Where an interrupted sweep continues (``tecctl excite --resume DIR``).

A sweep log holds whole runs and, after an interruption, part of one. Resuming keeps the prefix
of runs that are whole (as many rows as the profile's run has samples) and restarts the first
one that is not from its start: a run is the unit the fit's lags, splits and the grey-box's
segments are built on, and a run stitched from two halves (a gap, a module that drifted off the
run's start meanwhile) would be a run the profile never asked for.

It is only a continuation when it is the same sweep: the same profile (name, seed, and the
whole runs' own descriptions), driver, module, plant preset or defect, period and limits as the
log's meta; anything else is refused with one line.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError, LogError
from tecctl.jsonable import json_default
from tecctl.profiles import Profile

#: meta keys a resumed sweep must share with the log it continues
#: what the sweep records of each run's timing (tecctl.sweep), beside the profile's description
RUN_TIMING_KEYS = ("at_rest", "gap_s", "off_s")
MATCHED = ("driver", "module", "preset", "defect", "profile", "profile_seed", "sample_period_s",
           "limits")


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value, default=json_default))


def resume_point(path: str | Path, meta: dict[str, Any], profile: Profile) -> int:
    """How many of ``profile``'s runs the incomplete log at ``path`` holds whole (the run the
    resumed sweep starts at); :class:`ConfigError` / :class:`LogError` (one line) when the log
    cannot be continued by this sweep (``meta``: what this command would write)."""
    from tecctl.inputs import read_json
    from tecctl.log.loader import load_log

    p = Path(path)
    where = f"--resume {p}"
    if not (p / "meta.json").is_file() or not (p / "samples.csv").is_file():
        raise ConfigError(f"{where}: not a tecctl log (needs meta.json and samples.csv); "
                          "nothing to resume")
    old = read_json(p / "meta.json", "log metadata", error=LogError)
    if not isinstance(old, dict) or old.get("kind", "sweep") != "sweep":
        raise ConfigError(f"{where}: not a sweep log written by `tecctl excite`")
    if old.get("complete"):
        raise ConfigError(f"{where}: the sweep is complete; nothing to resume")
    for key in MATCHED:
        if _plain(old.get(key)) != _plain(meta.get(key)):
            raise ConfigError(f"{where}: the log was swept with {key} {old.get(key)!r}, this "
                              f"command gives {meta.get(key)!r}; resume with the original "
                              "sweep's options")
    with (p / "samples.csv").open() as f:
        has_rows = bool(f.readline()) and bool(f.readline().strip())
    counts: Counter[int] = Counter()  # rows per run, as the loader reads them (a torn row: none)
    if has_rows:
        counts.update(load_log(p, allow_incomplete=True).data["run"].astype(int).tolist())
    entries = old.get("runs") or []
    if len(entries) > len(profile.runs) or max(counts, default=-1) >= len(profile.runs):
        raise ConfigError(f"{where}: the log holds more runs than profile {profile.name!r} has")
    whole = 0
    for k, run in enumerate(profile.runs):
        if k >= len(entries) or counts.get(k, 0) != len(run.current):
            break
        # (what the sweep measured of the run, its timing and start, is not the profile's)
        said = {key: v for key, v in entries[k].items()
                if key not in ("run", "n_samples", "late_samples", *RUN_TIMING_KEYS)}
        if _plain(said) != _plain(run.info()):
            raise ConfigError(f"{where}: run {k} of the log is not run {k} of profile "
                              f"{profile.name!r} as this command builds it (another seed, "
                              "duration cap or profile file?)")
        whole += 1
    return whole
