"""One exception tree for tecctl. The CLI turns any :class:`TecctlError` into a one-line message
and a non-zero exit; everything else is a bug and keeps its traceback.

::

    TecctlError
     +-- ConfigError            bad profile / scenario / option / model file
     +-- LogError               a sweep log that is missing, malformed or incomplete
     +-- DriverError            anything a driver raises
     |    +-- DriverNotAvailable    unknown driver, or a dependency / port that is missing
     |    +-- DriverInitError       the board did not come up (wrong id, refused settings)
     |    +-- DriverOperationError  a command failed (device error reply, protocol violation)
     |    |    +-- DeviceError          the board answered with an error code
     |    +-- DriverTimeout         no (valid) reply in time, after retries
     |    +-- LinkTooSlow           samples kept being taken late: the link cannot keep the period
     +-- LimitTrip              a safety limit (current clamp, Tc window, runaway) stopped the run
 +-- CommissioningFailed    the board failed ``tecctl check`` (polarity, sensor, readback): exit 9
 +-- VerificationFailed     tuned gains failed their own closed-loop check (exit 5)
exit codes of a fit that did not accept its module (no error): 6 rejected, 7 model unidentified,
8 unchecked (``VERDICT_EXIT``)
 +-- DatabaseError          the calibration record (tecctl.db): unreadable, newer schema, locked
exit code of a run that ended with a drift alert (no error): 10 (``EXIT_NEEDS_RECALIBRATION``)
"""

from __future__ import annotations

#: exit codes of a fit whose module was not accepted (``tecctl fit --accept``): the fit worked,
#: so no error line, but a line script that checks exit codes must not ship the module
#: (5 is `tecctl tune`'s "gains failed their own check", :class:`VerificationFailed`)
EXIT_REJECTED = 6  # the module is out of spec: a physical or closed-loop check failed
EXIT_MODEL_UNIDENTIFIED = 7  # no model of the module validated (it may be fine): refit, resweep
EXIT_UNCHECKED = 8  # the spec's checks could not run at all: nothing was accepted
VERDICT_EXIT = {"pass": 0, "reject": EXIT_REJECTED, "model-unidentified": EXIT_MODEL_UNIDENTIFIED,
                "unchecked": EXIT_UNCHECKED}


class TecctlError(Exception):
    """Base of every error tecctl reports to a user. ``exit_code`` is what the CLI exits with."""

    exit_code = 1


class ConfigError(TecctlError):
    exit_code = 2


class LogError(TecctlError):
    exit_code = 2


class DriverError(TecctlError):
    exit_code = 3


class DriverNotAvailable(DriverError):
    pass


class DriverInitError(DriverError):
    pass


class DriverOperationError(DriverError):
    pass


class DeviceError(DriverOperationError):
    """An error reply from the board, with its numeric ``code`` and the vendor's ``meaning``."""

    def __init__(self, code: int, meaning: str) -> None:
        super().__init__(f"device error {code}: {meaning}")
        self.code = code
        self.meaning = meaning


class DriverTimeout(DriverError):
    pass


class LinkTooSlow(DriverError):
    """Too many samples taken later than their schedule allows (lost replies, a slow line)."""


class LimitTrip(TecctlError):
    exit_code = 4


#: the exit code of a board that failed its commissioning check (``tecctl check``, and the check
#: ``excite`` / ``tune`` / ``control`` run first on a board): nothing drove the module
EXIT_CHECK_FAILED = 9
#: the exit code of a run that ended with an active drift alert: the module's model no longer
#: describes it ("needs recalibration", with the evidence in the calibration record); the run
#: itself completed
EXIT_NEEDS_RECALIBRATION = 10


class CommissioningFailed(TecctlError):
    """The board failed its commissioning check; ``result`` (a
    :class:`~tecctl.commission.CheckResult`) holds what was found."""

    exit_code = EXIT_CHECK_FAILED

    def __init__(self, message: str, result: object = None) -> None:
        super().__init__(message)
        self.result = result


EXIT_VERIFICATION_FAILED = 5


class VerificationFailed(TecctlError):
    """``tecctl tune``'s gains failed their closed-loop check on every try (nothing written);
    ``verification`` (a :class:`~tecctl.control.tuning.Verification`) holds the tries."""

    exit_code = EXIT_VERIFICATION_FAILED

    def __init__(self, message: str, verification: object = None) -> None:
        super().__init__(message)
        self.verification = verification


class DatabaseError(TecctlError):
    exit_code = 2


#: every exit code a tecctl command can end with, and what a line script may conclude from it:
#: the README's table is :func:`exit_code_table` (tests/test_exit_codes.py checks both that it
#: is and that every code raised anywhere is here)
EXIT_CODES: dict[int, str] = {
    0: "success; a fit or `accept`: the module is accepted (verdict pass)",
    1: "a run that failed; `fit` on several logs: at least one module failed (its line says "
       "why; `--json` gives each module's verdict)",
    2: "bad input: an option, profile, spec, station file, log or model, the calibration record",
    3: "a driver or board fault: the port did not open, no reply, a device error",
    4: "a safety limit tripped: the Tc window, the current limit, runaway",
    EXIT_VERIFICATION_FAILED: "`tune`: the gains failed their own closed-loop check (nothing "
                              "written)",
    EXIT_REJECTED: "the module is REJECTED: a physical or closed-loop check failed (`fit "
                   "--accept`, `fit` batch, `accept`)",
    EXIT_MODEL_UNIDENTIFIED: "no model of the module validated (it may be fine): refit or "
                             "resweep",
    EXIT_UNCHECKED: "no check of the acceptance spec could run: nothing was accepted",
    EXIT_CHECK_FAILED: "the board failed its commissioning check (`check`, and the one "
                       "`excite` / `tune` / `control` run first on a board)",
    EXIT_NEEDS_RECALIBRATION: "`control`: the run completed, but the drift monitor raised a "
                              "\"needs recalibration\" alert (the fitted model no longer "
                              "describes the module; evidence in the record, `tecctl modules "
                              "show`)",
    129: "hung up (SIGHUP); the output is off and a log says so",
    130: "interrupted (Ctrl-C, SIGINT); the output is off and a log says so",
    143: "terminated (SIGTERM); the output is off and a log says so",
}


def exit_code_table() -> str:
    """The README's exit-code table (markdown), from :data:`EXIT_CODES`."""
    rows = ["| exit | meaning |", "|---|---|"]
    rows += [f"| {code} | {meaning} |" for code, meaning in sorted(EXIT_CODES.items())]
    return "\n".join(rows) + "\n"
