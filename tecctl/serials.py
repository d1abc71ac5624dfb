"""Module serials are identifiers, never paths.

A serial names a module in the calibration record and, through it, files and directories
(``OUT/<serial>``, ``<serial>-report.md``, ``PLOTS/<serial>``). One rule, checked here and only
here, at every way a serial comes in (``--module``, a sweep's ``meta.json``, the record, the
``report`` / ``modules show`` argument): a letter or digit first, then up to 63 letters, digits,
``.``, ``_`` or ``-``, and no ``..``. Such a name has no separator, cannot be ``.`` or ``..``, and
is never absolute, so ``root / serial`` stays inside ``root``; :func:`inside` checks that anyway
(resolved) before anything is written there.
"""

from __future__ import annotations

import re
from pathlib import Path

from tecctl.errors import ConfigError

SERIAL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
SERIAL_RULE = "a letter or digit, then up to 63 of A-Z a-z 0-9 . _ -, without '..'"


def serial_problem(value: object) -> str | None:
    """Why ``value`` is not a valid serial, or None when it is one."""
    if not isinstance(value, str):
        return f"must be a string, got {type(value).__name__}"
    if not SERIAL_RE.fullmatch(value):
        return f"{value!r} is not a serial ({SERIAL_RULE})"
    if ".." in value:
        return f"{value!r} is not a serial (no '..' in a serial)"
    return None


def validate_serial(value: object, where: str = "module serial") -> str:
    """``value`` if it is a valid serial, else a one-line :class:`ConfigError` naming ``where``
    (the option, file or key it came from)."""
    why = serial_problem(value)
    if why is not None:
        raise ConfigError(f"{where}: {why}")
    assert isinstance(value, str)
    return value


def inside(root: str | Path, name: str) -> Path:
    """``root / name``, refused (one-line :class:`ConfigError`) unless it resolves strictly
    inside ``root`` (a name that is a path, or a symlink out of ``root``)."""
    base = Path(root).resolve()
    dest = (Path(root) / name)
    resolved = dest.resolve()
    if resolved == base or base not in resolved.parents:
        raise ConfigError(f"{dest}: resolves to {resolved}, outside the output {base}")
    return dest
