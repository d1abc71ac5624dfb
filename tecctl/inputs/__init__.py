"""One validated input layer: every file tecctl reads (profiles, scenarios, acceptance specs, the
ASCII driver's command tables, gains files, a sweep log's ``meta.json``, a model's ``meta.json``)
and every range-checked command-line option goes through here.

* :mod:`tecctl.inputs` (this module, no pydantic: the CLI's option callbacks import it, and
  ``tecctl --help`` stays instant): reading a file (size, UTF-8, TOML/JSON syntax),
  :func:`check_number` and the option callbacks :func:`option_check`.
* :mod:`tecctl.inputs.schema`: the pydantic machinery: value types (:func:`Number`,
  :func:`Integer`, ``Text``, :func:`Window`, …), :class:`Doc` (a table people write: every key
  declared, unknown keys refused with a "did you mean"), :class:`WrittenDoc` (a file tecctl
  writes: the keys it reads are checked, more are kept) and :func:`validate`.
* :mod:`tecctl.inputs.documents`: the schema of each file.

Every problem is one line naming the file, the key and what is allowed::

    mine.toml: runs[0].amplitude: must be a finite number, got nan
    scen.toml: unknown key 'setpoint' (did you mean 'setpoints'?); allowed: description, ...
    --timeout: must be > 0, got 0.0

raised as a :class:`~tecctl.errors.ConfigError` (exit 2), or as the loader's own class (a log's
:class:`~tecctl.errors.LogError`, also exit 2). The loaders keep their public functions and
return types: a schema only validates, the loaders build their objects from the document as
read (so a valid file gives bit-identical results).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError, TecctlError

#: a file larger than this is refused before it is parsed (a profile or spec is a few kB)
MAX_FILE_BYTES = 1 << 20
#: the longest list any document may hold (runs, setpoints, disturbances, levels, …)
MAX_ITEMS = 10_000
#: the longest text value (names, descriptions, command strings)
MAX_TEXT = 4_000
#: temperatures a setpoint or a start may name (°C): wider than any TEC module survives
TEMP_RANGE = (-60.0, 150.0)
#: the longest run of one profile and the longest scenario (s): a day
MAX_DURATION_S = 86_400.0


# ------------------------------------------------------------------------------ reading files
def read_text(path: str | Path, what: str, error: type[TecctlError] = ConfigError) -> str:
    """The UTF-8 text of ``path``; a missing, unreadable, huge or non-UTF-8 file is one line."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise error(f"{p}: {what} is {size} bytes, at most {MAX_FILE_BYTES} are read")
        raw = p.read_bytes()
    except OSError as exc:
        raise error(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: {what} is not UTF-8 text (byte {exc.start}: "
                    f"{raw[exc.start:exc.start + 1]!r})") from None


def parse_toml(text: str, source: str, how: str = "malformed TOML") -> dict[str, Any]:
    """``text`` parsed as TOML; a syntax error is ``"{source}: {how} (...)"``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: {how} ({exc})") from None


def read_json(path: str | Path, what: str, error: type[TecctlError] = ConfigError,
              limit: int = 64 * MAX_FILE_BYTES) -> Any:
    """``path`` parsed as JSON (UTF-8, at most ``limit`` bytes: by default 64 MiB, as a log's
    or a model's meta holds its history); malformed JSON is ``"{path}: malformed JSON (...)"``."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise error(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    if len(raw) > limit:
        raise error(f"{p}: {what} is {len(raw)} bytes, at most {limit} are read")
    try:
        return json.loads(raw.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{p}: malformed JSON ({exc})") from None


# --------------------------------------------------------------------------- value checkers
def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _bounds_text(ge: float | None, gt: float | None, le: float | None, lt: float | None) -> str:
    def f(x: float) -> str:
        return str(x) if isinstance(x, int) else f"{x:g}"

    lo = f">= {f(ge)}" if ge is not None else f"> {f(gt)}" if gt is not None else ""
    hi = f"<= {f(le)}" if le is not None else f"< {f(lt)}" if lt is not None else ""
    return " and ".join(x for x in (lo, hi) if x)


def check_number(v: Any, *, ge: float | None = None, gt: float | None = None,
                 le: float | None = None, lt: float | None = None, integer: bool = False,
                 why: str | None = None) -> float | int:
    """``v`` as a finite number within the bounds (an int when ``integer``), else ValueError
    with what is allowed (``why`` replaces the wording of a range failure)."""
    kind = "an integer" if integer else "a number"
    if integer and not (isinstance(v, int) and not isinstance(v, bool)):
        raise ValueError(f"must be {kind}, got {v!r}")
    if not _is_number(v):
        raise ValueError(f"must be {kind}, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"must be a finite number, got {v!r}")
    if ((ge is not None and v < ge) or (gt is not None and v <= gt)
            or (le is not None and v > le) or (lt is not None and v >= lt)):
        raise ValueError(why or f"must be {_bounds_text(ge, gt, le, lt)}, got {v!r}")
    return int(v) if integer else v


# -------------------------------------------------------------------------------- options
def option_check(name: str, **bounds: Any) -> Callable[[Any], Any]:
    """A typer callback range-checking option ``name`` (None passes: unset)."""
    def callback(value: Any) -> Any:
        if value is None:
            return None
        if isinstance(value, list):
            return [callback(v) for v in value]
        if isinstance(value, str):
            if not value.strip():
                raise ConfigError(f"{name}: must not be empty")
            if "\x00" in value:
                raise ConfigError(f"{name}: must not hold a NUL character")
            return value
        try:
            check_number(value, **bounds)
        except ValueError as exc:
            raise ConfigError(f"{name}: {exc}") from None
        return value
    return callback


SEED_MAX = 2**32 - 1  # numpy seeds are any non-negative int; 32 bits are what the CLI documents
