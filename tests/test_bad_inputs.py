"""The bad-input corpus: every file tecctl reads and every range-checked option, made bad in
every way that applies, against the commands that read them.

Cases are generated, not written by hand: for each loader (profile, scenario, acceptance spec,
gains file, a log's meta.json, a model's meta.json, the ASCII command table) x each of its keys
x each bad kind (missing, wrong type, NaN, ±inf, out of range, empty, huge, unknown key,
non-UTF-8, malformed); for each command x option x bad value. Each runs in-process (typer's
CliRunner) in its own empty directory and must give exactly one ``error:`` line, exit 2, no
traceback, nothing written (the directory listing is unchanged), within a bounded time.

The hypothesis part feeds random TOML/JSON documents to every loader: each is a ConfigError
(LogError for a log) or a valid object, never another exception.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from tecctl import __version__
from tecctl.cli import app
from tecctl.errors import ConfigError, LogError

BAD_INPUT = 2
CASE_SECONDS = 20.0  # one case's wall-clock bound (a loaded 2-core machine)


# ------------------------------------------------------------------------------ TOML writer
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict[str, Any]) -> str:
    """``doc`` as TOML: scalars and lists first, then sub-tables, then arrays of tables."""
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    arrays: list[tuple[str, list[dict[str, Any]]]] = []
    for k, v in doc.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{json.dumps(str(k))} = {_toml_value(v)}")
    for k, t in tables:
        lines.append(f"[{json.dumps(str(k))}]")
        lines += [f"{json.dumps(str(a))} = {_toml_value(b)}" for a, b in t.items()]
    for k, arr in arrays:
        for t in arr:
            lines.append(f"[[{json.dumps(str(k))}]]")
            lines += [f"{json.dumps(str(a))} = {_toml_value(b)}" for a, b in t.items()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- valid documents
PROFILE = {"name": "p", "description": "corpus", "sample_period": 0.1, "seed": 1,
           "runs": [{"kind": "sine", "duration": 2.0, "initial_tc": 25.0, "amplitude": 0.5,
                     "frequency": 0.1, "offset": 0.0, "phase": 0.0}]}
PROFILE_STEP = {"sample_period": 0.1, "runs": [{"kind": "step", "duration": 2.0,
                                                 "levels": [0.0, 0.2]}]}
PROFILE_GEN = {"sample_period": 0.1, "generate": {"runs": 2, "duration": [1.0, 2.0],
                                                  "initial_tc": [20.0, 30.0],
                                                  "amplitude": [0.1, 0.5],
                                                  "families": ["sine", "step"]}}
SCENARIO = {"name": "s", "description": "corpus", "duration": 1.0, "initial_tc": 25.0,
            "setpoints": [[0.0, 25.0], [0.5, 25.5]],
            "disturbances": [{"kind": "current", "start": 0.2, "duration": 0.1,
                              "amplitude": 0.1}]}
SPEC = {"name": "x", "description": "corpus",
        "fit": {"min_validation_r2": 0.9, "max_greybox_rmse_mk": 5.0, "greybox_validated": True},
        "physical": {"tec_resistance_ohm": [0.5, 2.0]},
        "closed_loop": {"controller": "pid", "scenario": "step", "max_settling_s": 10.0,
                        "max_overshoot_mk": 50.0, "seed": 0}}


def gains_doc() -> dict[str, Any]:
    from tecctl.control.tuning import Fopdt, TuneResult, Verification, VerifyTry

    ver = Verification(driver="sim", setpoint_c=25.0, step_k=1.0, hold_s=10.0,
                       criteria={"band_k": 0.01},
                       tries=[VerifyTry(kp=1.0, ki=0.1, kd=0.0, tracking_time_s=5.0, detune=1.0,
                                        metrics={"overshoot_mk": 1.0}, failures=[])])
    res = TuneResult(method="relay", rule="amigo", kp=1.0, ki=0.1, kd=0.05, setpoint_weight=0.5,
                     derivative_tau_s=0.01, tracking_time_s=5.0,
                     fopdt=Fopdt(gain_k_per_a=2.0, tau_s=10.0, delay_s=0.1), verification=ver)
    return {"kind": "tecctl-autotune", **res.to_dict()}


LOG_META = {"format": "tecctl-log/1", "kind": "sweep", "module": "SN1", "complete": True,
            "end_reason": "completed", "sample_period_s": 0.1, "n_samples": 4,
            "runs": [{"run": 0, "n_samples": 4}]}
LOG_CSV = "run,t_s,tc_c,i_set_a,i_meas_a\n" + "".join(
    f"0,{0.1 * k:.1f},25.0,0.1,0.1\n" for k in range(4))


def model_meta() -> dict[str, Any]:
    from tecctl.surrogate.schema import FORMAT

    return {"format": FORMAT, "tecctl_version": __version__, "created": "2026-01-01T00:00:00",
            "module": "SN1", "variant": "arxk", "greybox": None}


# ------------------------------------------------------------------------------- bad kinds
BOOL_BAD: dict[str, Any] = {"number": 1, "string": "yes", "list": [True]}
NUMBER_BAD: dict[str, Any] = {"string": "x", "nan": math.nan, "inf": math.inf,
                              "-inf": -math.inf, "huge": 1e300, "-huge": -1e300, "bool": True,
                              "list": [1.0], "table": {"a": 1}}
TEXT_BAD: dict[str, Any] = {"number": 1, "list": ["a"], "huge": "x" * 10_000}
LIST_BAD: dict[str, Any] = {"empty": [], "string": "x", "nan-item": [math.nan],
                            "string-item": ["x"], "huge": [0.0] * 20_000}


@dataclass
class Loader:
    """A file kind: a valid document, how it is written, and the command that reads it."""

    name: str
    doc: Callable[[], dict[str, Any]]
    fmt: str  # "toml" or "json"
    file: str  # the path written, relative to the case's directory
    argv: list[str]
    #: key path -> the bad kinds that apply ("number", "text", "list"); required keys may go
    fields: dict[tuple[Any, ...], str] = field(default_factory=dict)
    required: tuple[tuple[Any, ...], ...] = ()
    tables: tuple[tuple[Any, ...], ...] = ((),)  # where an unknown key is tried
    extra_files: dict[str, str] = field(default_factory=dict)
    #: (key path, bad kind) that is a valid value for this file (an empty optional list)
    valid: frozenset[tuple[tuple[Any, ...], str]] = frozenset()
    written: bool = False  # a file tecctl writes (64 MiB may be read: no "huge" case)


LOADERS = [
    Loader("profile", lambda: json.loads(json.dumps(PROFILE)), "toml", "p.toml",
           ["excite", "--out", "out", "--profile", "p.toml"],
           fields={("sample_period",): "number", ("seed",): "number", ("name",): "text",
                   ("description",): "text", ("runs",): "list",
                   **{("runs", 0, k): "number" for k in ("duration", "initial_tc", "amplitude",
                                                        "frequency", "offset", "phase")},
                   ("runs", 0, "kind"): "text"},
           required=(("runs",), ("runs", 0, "kind"), ("runs", 0, "duration")),
           tables=((), ("runs", 0))),
    Loader("profile-step", lambda: json.loads(json.dumps(PROFILE_STEP)), "toml", "p.toml",
           ["excite", "--out", "out", "--profile", "p.toml"],
           fields={("runs", 0, "levels"): "list"}, tables=(("runs", 0),)),
    Loader("profile-generate", lambda: json.loads(json.dumps(PROFILE_GEN)), "toml", "p.toml",
           ["excite", "--out", "out", "--profile", "p.toml"],
           fields={("generate", "runs"): "number", ("generate", "duration"): "list",
                   ("generate", "initial_tc"): "list", ("generate", "amplitude"): "list",
                   ("generate", "families"): "list"},
           tables=(("generate",),)),
    Loader("scenario", lambda: json.loads(json.dumps(SCENARIO)), "toml", "s.toml",
           ["control", "-c", "pid", "--scenario", "s.toml", "--db", "none"],
           fields={("duration",): "number", ("initial_tc",): "number", ("name",): "text",
                   ("description",): "text", ("setpoints",): "list",
                   ("setpoints", 0): "list", ("disturbances",): "list",
                   **{("disturbances", 0, k): "number" for k in ("start", "duration",
                                                                 "amplitude")},
                   ("disturbances", 0, "kind"): "text"},
           required=(("duration",), ("setpoints",), ("disturbances", 0, "start"),
                     ("disturbances", 0, "amplitude")),
           tables=((), ("disturbances", 0)),
           valid=frozenset({(("disturbances",), "empty")})),
    Loader("spec", lambda: json.loads(json.dumps(SPEC)), "toml", "spec.toml",
           ["accept", "nolog", "--accept", "spec.toml"],
           fields={("name",): "text", ("description",): "text",
                   ("fit", "min_validation_r2"): "number",
                   ("fit", "max_greybox_rmse_mk"): "number",
                   ("fit", "greybox_validated"): "bool",
                   ("physical", "tec_resistance_ohm"): "list",
                   ("closed_loop", "max_settling_s"): "number",
                   ("closed_loop", "max_overshoot_mk"): "number",
                   ("closed_loop", "seed"): "number", ("closed_loop", "controller"): "text",
                   ("closed_loop", "scenario"): "text"},
           tables=((), ("fit",), ("physical",), ("closed_loop",))),
    Loader("gains", gains_doc, "json", "g.json",
           ["control", "-c", "autotuned-pid", "--gains", "g.json", "--db", "none"],
           fields={**{(k,): "number" for k in ("kp", "ki", "kd", "setpoint_weight",
                                               "derivative_tau_s", "tracking_time_s",
                                               "limit_a")},
                   ("method",): "text", ("rule",): "text",
                   **{("fopdt", k): "number" for k in ("gain_k_per_a", "tau_s", "delay_s")},
                   ("verification", "setpoint_c"): "number",
                   ("verification", "tries"): "list",
                   ("verification", "tries", 0, "kp"): "number",
                   ("verification", "tries", 0, "detune"): "number"},
           required=(("kp",), ("fopdt",), ("fopdt", "tau_s"), ("method",)),
           tables=((), ("fopdt",), ("verification",), ("verification", "tries", 0))),
    Loader("log-meta", lambda: json.loads(json.dumps(LOG_META)), "json", "log/meta.json",
           ["accept", "log", "--accept", "default"],
           fields={("sample_period_s",): "number", ("n_samples",): "number",
                   ("complete",): "bool", ("module",): "text", ("format",): "text",
                   ("end_reason",): "text", ("runs",): "list"},
           required=(("format",), ("sample_period_s",)), tables=(),
           extra_files={"log/samples.csv": LOG_CSV}, written=True,
           valid=frozenset({(("runs",), "empty")})),
    Loader("model-meta", model_meta, "json", "m/meta.json",
           ["control", "-c", "arxk+pid", "--model", "m", "--db", "none"],
           fields={("format",): "text", ("tecctl_version",): "text", ("variant",): "text",
                   ("greybox",): "text"},
           required=(("format",), ("variant",)), tables=(),
           extra_files={"m/model.safetensors": ""}, written=True),
]


def _set(doc: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        doc = doc[p]
    doc[path[-1]] = value


def _delete(doc: Any, path: tuple[Any, ...]) -> None:
    for p in path[:-1]:
        doc = doc[p]
    del doc[path[-1]]


def _encode(loader: Loader, doc: dict[str, Any]) -> bytes:
    return (to_toml(doc) if loader.fmt == "toml" else json.dumps(doc)).encode()


@dataclass
class Case:
    id: str
    argv: list[str]
    files: dict[str, bytes]
    code: int = BAD_INPUT  # an unknown driver is a driver error (3, tecctl.commands.common)


def file_cases() -> Iterator[Case]:
    bad_of = {"number": NUMBER_BAD, "text": TEXT_BAD, "list": LIST_BAD, "bool": BOOL_BAD}
    for ld in LOADERS:
        extra = {k: v.encode() for k, v in ld.extra_files.items()}

        def case(tag: str, body: bytes, ld: Loader = ld, extra: dict[str, bytes] = extra) -> Case:
            return Case(f"{ld.name}-{tag}", ld.argv, {**extra, ld.file: body})

        for path, kind in ld.fields.items():
            key = ".".join(map(str, path))
            for bad, value in bad_of[kind].items():
                if (path, bad) in ld.valid:
                    continue
                doc = ld.doc()
                _set(doc, path, value)
                yield case(f"{key}={bad}", _encode(ld, doc))
        for path in ld.required:
            doc = ld.doc()
            _delete(doc, path)
            yield case(f"missing-{'.'.join(map(str, path))}", _encode(ld, doc))
        for table in ld.tables:
            doc = ld.doc()
            where = doc
            for p in table:
                where = where[p]
            first = next(iter(where))
            where[first[:-1] + "_"] = 1  # a misspelt key
            yield case(f"unknown-key-in-{'.'.join(map(str, table)) or 'top'}", _encode(ld, doc))
        good = _encode(ld, ld.doc())
        yield case("non-utf8", good.replace(b"corpus", b"corp\xff\xfeus") if b"corpus" in good
                   else b"\xff\xfe" + good)
        yield case("latin1-bytes", b"\xe9" + good)
        yield case("malformed", good[: len(good) // 2] + b"\n[[[\n")
        yield case("empty", b"")
        yield case("not-a-table", b"[1, 2]" if ld.fmt == "json" else b"x = [1, 2\n")
        if not ld.written:
            yield case("huge", good + (b" " * (2 << 20) if ld.fmt == "json" else
                                       b"# pad\n" * (400_000)))


# ------------------------------------------------------------------------------- option cases
LINK = {"--timeout": ["0", "-1", "nan", "inf", "abc", "1e9"], "--address": ["300", "-1", "abc"],
        "--baud": ["0", "-5", "abc"], "--port": [""], "--interface": [""], "--channel": [""],
        "--current-limit": ["0", "-1", "nan", "inf", "abc"], "--tc-min": ["nan", "abc", "90"],
        "--tc-max": ["nan", "inf", "-20"], "--seed": ["-1", "99999999999", "abc", "1.5"],
        "--module": ["../x", "", "a b"], "--driver": ["nope"], "--bogus": ["1"]}
COMMANDS: dict[str, tuple[list[str], dict[str, list[str]]]] = {
    "excite": (["excite", "--out", "out"], {
        **LINK, "--duration": ["0", "-1", "nan", "inf", "abc"], "--profile": ["nope", "x.toml"],
        "--station": [""], "--lot": [""]}),
    "control": (["control", "-c", "pid", "--db", "none"], {
        **LINK, "--meas-noise-mk": ["0", "nan", "-1"], "--q-dist": ["0", "nan"],
        "--q-boost": ["0.5", "nan"], "--preroll": ["-1", "nan"],
        "--overshoot-mk": ["5", "nan", "-1"], "--controller": ["nope"],
        "--scenario": ["nope", "x.toml"]}),
    "tune": (["tune", "--out", "g.json"], {
        **LINK, "--setpoint": ["1000", "nan", "-100", "90"], "--check-tries": ["0", "1000"],
        "--detune": ["0", "1", "nan"], "--check-step": ["0", "nan", "100"],
        "--relay-a": ["0", "nan", "-1"], "--hysteresis-mk": ["0", "nan"], "--preroll": ["-1"],
        "--search-evals": ["1", "-1"], "--method": ["nope"], "--rule": ["nope"],
        "--from-log": ["nolog"]}),
    "accept": (["accept", "nolog"], {
        **{k: v for k, v in LINK.items() if k != "--driver"}, "--accept": ["nope", "none"]}),
    "fit": (["fit", "nolog", "--out", "m"], {
        "--threads": ["0", "99999", "abc"], "--max-epochs": ["0", "-1"], "--workers": ["0"],
        "--budget": ["abc", "0%", "200%", "-5"], "--model": ["nope"],
        "--u-decimation": ["nope"], "--seed": ["-1", "abc"], "--cluster": [""],
        "--accept": ["nope"], "--bogus": ["1"]}),
    "emulate": (["emulate", "mecom"], {
        "--tcp": ["70000", "-1", "abc"], "--host": [""], "--duration": ["nan", "0", "-1", "inf"],
        "--watchdog": ["nan", "-1", "inf"], "--fault-delay": ["nan", "-1"], "--seed": ["-1"],
        "--address": ["300", "-1"], "--fault": ["nope", ""], "--bogus": ["1"]}),
    "report": (["report"], {"": ["../x", "", "a b", "x" * 100]}),
    "modules-show": (["modules", "show"], {"": ["../x", "", "a/b"]}),
    "modules": (["modules"], {"": ["nope"], "--bogus": ["1"]}),
    "info": (["drivers"], {"--bogus": ["1"], "": ["extra"]}),
    "profiles": (["profiles"], {"--bogus": ["1"], "": ["extra"]}),
    "root": ([], {"": ["exite", "--nope"]}),
}


def option_cases() -> Iterator[Case]:
    for cmd, (base, options) in COMMANDS.items():
        for opt, values in options.items():
            for v in values:
                argv = [*base, *([opt] if opt else []), v]
                yield Case(f"{cmd}{opt or ' arg'}={v[:12]!r}", argv, {},
                           3 if opt == "--driver" else BAD_INPUT)
    for board in ("can",):  # options that contradict each other
        yield Case(f"emulate-{board}-tcp", ["emulate", board, "--tcp", "5000"], {})
    yield Case("emulate-unknown-board", ["emulate", "nope"], {})
    yield Case("control-absent-gains", ["control", "-c", "autotuned-pid", "--gains", "absent.json",
                                        "--db", "none"], {})
    yield Case("emulate-tcp-and-pty", ["emulate", "mecom", "--tcp", "5000", "--pty"], {})


CASES = [*file_cases(), *option_cases()]


def _stratum(case: Case) -> str:
    """What a case stands for: a file kind's bad kind (``profile:nan``, ``profile:non-utf8``)
    or a command's option (``excite:--timeout``)."""
    head, _, tail = case.id.partition("=")
    if tail and case.files:  # a key made bad: the loader and the kind of bad value
        return f"{case.id.split('-')[0]}:{tail}"
    if case.files:
        return case.id
    return head.split("=")[0]


def _params() -> list[Any]:
    """Every case; the first of each stratum in the default run, the rest in the slow pass
    (the whole corpus takes about a minute, its default part ~20 s)."""
    seen: set[str] = set()
    out = []
    for c in CASES:
        key = _stratum(c)
        out.append(pytest.param(c, id=c.id, marks=() if key not in seen else (pytest.mark.slow,)))
        seen.add(key)
    return out


def _listing(root: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(root)), p.stat().st_size) for p in root.rglob("*"))


@pytest.mark.parametrize("case", _params())
def test_bad_input_is_one_error_line(case: Case, tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for rel, body in case.files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(body)
    before = _listing(tmp_path)
    t0 = time.monotonic()
    res = CliRunner().invoke(app, case.argv)
    elapsed = time.monotonic() - t0
    out = res.output
    assert res.exit_code == case.code, (case.argv, out, res.exception)
    assert "Traceback" not in out, out
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, out
    assert res.stdout == "", res.stdout  # nothing for a script to mistake for a result
    assert _listing(tmp_path) == before, "a bad input wrote something"
    assert elapsed < CASE_SECONDS, f"{elapsed:.1f} s"


def test_the_corpus_is_large_and_covers_every_command() -> None:
    assert len(CASES) >= 300
    commands = {c.argv[0] if c.argv else "root" for c in CASES}
    assert {"excite", "fit", "tune", "control", "accept", "emulate", "report", "modules",
            "drivers", "profiles"} <= commands


def test_each_valid_base_document_loads(tmp_path: Path) -> None:
    """The corpus's bases are valid: each bad case fails for its own change."""
    from tecctl.acceptance import load_spec
    from tecctl.control.scenarios import load_scenario
    from tecctl.control.tuning import TuneResult
    from tecctl.log import load_log
    from tecctl.profiles import load_profile

    for name, doc in (("p.toml", PROFILE), ("q.toml", PROFILE_STEP), ("r.toml", PROFILE_GEN)):
        (tmp_path / name).write_text(to_toml(doc))
        assert load_profile(str(tmp_path / name)).runs
    (tmp_path / "s.toml").write_text(to_toml(SCENARIO))
    assert load_scenario(str(tmp_path / "s.toml")).duration == 1.0
    (tmp_path / "spec.toml").write_text(to_toml(SPEC))
    assert load_spec(tmp_path / "spec.toml").closed_loop is not None
    (tmp_path / "g.json").write_text(json.dumps(gains_doc()))
    assert TuneResult.load(tmp_path / "g.json").verified
    (tmp_path / "log").mkdir()
    (tmp_path / "log" / "meta.json").write_text(json.dumps(LOG_META))
    (tmp_path / "log" / "samples.csv").write_text(LOG_CSV)
    assert load_log(tmp_path / "log").n_samples == 4


def test_disturbance_kinds_agree() -> None:
    from tecctl.control import scenarios
    from tecctl.inputs import documents

    assert scenarios.DISTURBANCE_KINDS == documents.DISTURBANCE_KINDS


# ---------------------------------------------------------------------------------- fuzzing
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_keys = st.sampled_from(["name", "description", "sample_period", "seed", "runs", "generate",
                         "kind", "duration", "amplitude", "levels", "setpoints", "disturbances",
                         "start", "initial_tc", "fit", "physical", "closed_loop", "commands",
                         "kp", "fopdt", "format", "sample_period_s", "complete", "x"])
_values = st.recursive(_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(_keys, inner, max_size=5)), max_leaves=12)
_docs = st.dictionaries(_keys, _values, max_size=6)
FUZZ = settings(max_examples=50, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _no_none(o: Any) -> Any:  # TOML has no null
    if isinstance(o, dict):
        return {k: _no_none(v) for k, v in o.items() if v is not None}
    if isinstance(o, list):
        return [_no_none(v) for v in o if v is not None]
    return o


def _toml_roundtrip(doc: dict[str, Any]) -> dict[str, Any]:
    import tomllib

    try:
        return tomllib.loads(to_toml(_no_none(doc)))
    except (tomllib.TOMLDecodeError, TypeError):
        return _no_none(doc)


def _fuzz_profile(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl.profiles import build_profile

    build_profile(_toml_roundtrip(doc), "fuzz.toml", max_current=1.5)


def _fuzz_scenario(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl.control.scenarios import parse_scenario

    parse_scenario(_toml_roundtrip(doc), "fuzz.toml")


def _fuzz_spec(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl.acceptance import load_spec

    (tmp / "fuzz.toml").write_text(to_toml(_no_none(doc)))
    load_spec(tmp / "fuzz.toml")


def _fuzz_table(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl_drivers.ascii import load_table

    load_table(_toml_roundtrip(doc))


def _fuzz_gains(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl.control.tuning import TuneResult

    base = gains_doc()
    base.update(doc)
    (tmp / "g.json").write_text(json.dumps(base))
    TuneResult.load(tmp / "g.json", require_verified=False)


def _fuzz_log(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl.log import load_log

    meta = {**LOG_META, **doc}
    (tmp / "log").mkdir(exist_ok=True)
    (tmp / "log" / "meta.json").write_text(json.dumps(meta))
    (tmp / "log" / "samples.csv").write_text(LOG_CSV)
    load_log(tmp / "log", allow_incomplete=True)


def _fuzz_model(doc: dict[str, Any], tmp: Path) -> None:
    from tecctl.surrogate.artifact import find_models, load_artifact

    (tmp / "m").mkdir(exist_ok=True)
    (tmp / "m" / "meta.json").write_text(json.dumps({**model_meta(), **doc}))
    (tmp / "m" / "model.safetensors").write_bytes(b"")
    find_models(tmp / "m")
    load_artifact(tmp / "m")


FUZZED = {"profile": _fuzz_profile, "scenario": _fuzz_scenario, "spec": _fuzz_spec,
          "ascii-table": _fuzz_table, "gains": _fuzz_gains, "log-meta": _fuzz_log,
          "model-meta": _fuzz_model}


@pytest.mark.parametrize("loader", list(FUZZED))
def test_fuzzed_documents_are_config_errors_or_valid(loader: str, tmp_path: Path) -> None:
    run = FUZZED[loader]

    @FUZZ
    @given(doc=_docs)
    def check(doc: dict[str, Any]) -> None:
        with contextlib.suppress(ConfigError, LogError):  # the one error a bad file may give
            run(doc, tmp_path)

    check()


def test_fuzzed_profile_runs_are_config_errors_or_valid() -> None:
    """Random [[runs]] entries of a real waveform: the waveform builders never see bad values."""
    from tecctl.inputs.documents import WAVEFORM_PARAMS
    from tecctl.profiles import build_profile

    run = st.fixed_dictionaries(
        {"kind": st.sampled_from(sorted(WAVEFORM_PARAMS)),
         "duration": st.one_of(st.floats(0.0, 30.0), st.integers(-5, 30))},
        optional={k: _scalars | st.lists(_scalars, max_size=3)
                  for k in sorted({p for ps in WAVEFORM_PARAMS.values() for p in ps})})

    @FUZZ
    @given(runs=st.lists(run, min_size=1, max_size=3))
    def check(runs: list[dict[str, Any]]) -> None:
        try:
            prof = build_profile({"runs": _no_none(runs)}, "fuzz.toml")
        except ConfigError:
            return
        for r in prof.runs:
            assert r.current.shape == (round(r.duration / prof.sample_period),)
            assert all(math.isfinite(x) for x in r.current)

    check()

