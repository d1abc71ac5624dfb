"""The pydantic side of :mod:`tecctl.inputs`: value types, the two kinds of document and
:func:`validate` (one error line from a :class:`pydantic.ValidationError`)."""

from __future__ import annotations

import difflib
from collections.abc import Callable
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, model_validator

from tecctl.errors import ConfigError, TecctlError
from tecctl.inputs import MAX_ITEMS, MAX_TEXT, check_number


def Number(*, ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None, why: str | None = None) -> Any:
    """The annotated type of a finite float within bounds (TOML ints are numbers too)."""
    return Annotated[float, BeforeValidator(
        lambda v: float(check_number(v, ge=ge, gt=gt, le=le, lt=lt, why=why)))]


def Integer(*, ge: int | None = None, le: int | None = None, why: str | None = None) -> Any:
    """The annotated type of an integer within bounds (``1e9`` and ``7.0`` are not integers)."""
    return Annotated[int, BeforeValidator(
        lambda v: int(check_number(v, ge=ge, le=le, integer=True, why=why)))]


def _text(v: Any, *, empty: bool = True, limit: int = MAX_TEXT) -> str:
    if not isinstance(v, str):
        raise ValueError(f"must be text, got {v!r}")
    if not empty and not v.strip():
        raise ValueError("must not be empty")
    if len(v) > limit:
        raise ValueError(f"must be at most {limit} characters, got {len(v)}")
    return v


Text = Annotated[str, BeforeValidator(_text)]
Name = Annotated[str, BeforeValidator(lambda v: _text(v, empty=False, limit=200))]


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"must be true or false, got {v!r}")
    return v


Bool = Annotated[bool, BeforeValidator(_bool)]


def _list(v: Any, lo: int = 0, hi: int = MAX_ITEMS) -> list[Any]:
    if not isinstance(v, list):
        raise ValueError(f"must be a list, got {v!r}")
    if len(v) < lo:
        raise ValueError("must not be empty" if lo == 1 else f"needs at least {lo} items")
    if len(v) > hi:
        raise ValueError(f"may hold at most {hi} items, got {len(v)}")
    return v


def NumberList(*, lo: int = 1, hi: int = MAX_ITEMS, **bounds: Any) -> Any:
    """A list of ``lo``..``hi`` finite numbers within ``bounds``."""
    def check(v: Any) -> list[float]:
        out = []
        for k, x in enumerate(_list(v, lo, hi)):
            try:
                out.append(float(check_number(x, **bounds)))
            except ValueError as exc:
                raise ValueError(f"item {k}: {exc}") from None
        return out
    return Annotated[list[float], BeforeValidator(check)]


def Window(*, ordered: bool = True, **bounds: Any) -> Any:
    """``[low, high]``: two finite numbers within ``bounds``, low <= high."""
    def check(v: Any) -> tuple[float, float]:
        if not isinstance(v, list) or len(v) != 2:
            raise ValueError(f"must be [low, high], got {v!r}")
        lo, hi = (float(check_number(x, **bounds)) for x in v)
        if ordered and lo > hi:
            raise ValueError(f"has low {lo:g} above high {hi:g}")
        return lo, hi
    return Annotated[tuple[float, float], BeforeValidator(check)]


def OneOf(choices: tuple[str, ...] | list[str], what: str = "") -> Any:
    """Text that must be one of ``choices``."""
    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in choices:
            raise ValueError(f"{what or 'must be'} {v!r}: choose one of {', '.join(choices)}"
                             if what else f"must be one of {', '.join(choices)}, got {v!r}")
        return v
    return Annotated[str, BeforeValidator(check)]


# -------------------------------------------------------------------------------- documents
class Doc(BaseModel):
    """A table of a file people write: every key declared, none unknown."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            raise ValueError(f"must be a table, got {data!r}")
        allowed = sorted(cls.model_fields)
        for key in data:
            if key not in cls.model_fields:
                close = difflib.get_close_matches(str(key), allowed, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ValueError(f"unknown key {key!r}{hint}; allowed: {', '.join(allowed)}")
        return data


class WrittenDoc(BaseModel):
    """A file tecctl writes itself: the keys it reads are checked, others are kept."""

    model_config = ConfigDict(extra="allow", frozen=True)

    @model_validator(mode="before")
    @classmethod
    def _a_table(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            raise ValueError(f"must be a JSON object, got {type(data).__name__}")
        return data


def _key(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def problem(exc: ValidationError) -> tuple[tuple[Any, ...], str]:
    """The first error of ``exc``: its location (keys, list indices) and what is wrong."""
    err = exc.errors(include_url=False)[0]
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and "[" in p))  # union tags
    if err["type"] == "value_error":
        msg = str(err.get("ctx", {}).get("error", err["msg"]))
    elif err["type"] == "missing":
        msg = "is required"
    elif err["type"] == "extra_forbidden":
        msg = "unknown key"
    else:
        msg = f"{err['msg'][:1].lower()}{err['msg'][1:]}, got {err.get('input')!r}"
    return loc, msg


def validate(schema: type[BaseModel], data: Any, source: str,
             error: type[TecctlError] = ConfigError,
             phrase: Callable[[tuple[Any, ...]], str | None] | None = None) -> Any:
    """``data`` checked against ``schema`` (the validated model); a problem is one ``error``
    line: ``"{source}: {key}: {what is allowed}"`` (``phrase(loc)`` may name the table)."""
    try:
        return schema.model_validate(data)
    except ValidationError as exc:
        loc, msg = problem(exc)
        where = phrase(loc) if phrase is not None else None
        key = _key(loc)
        raise error(f"{source}: {where + ': ' if where else ''}{key + ': ' if key else ''}{msg}"
                    ) from None


