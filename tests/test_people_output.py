"""Issue 18 item 8, output for people: tables that fit 80 columns (no header cut with "…"),
``--help`` written for the terminal (docstrings not rewrapped mid-sentence, no ``<bool>`` /
``<list[…]>`` types, one example per command, ``arxk+pid`` and the ``--fault @N/@Ts`` syntax
documented), and progress from the steps that take seconds (grey-box identification, the
relay test and the closed-loop checks), off with --json or off a terminal."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from rich.console import Console
from typer.testing import CliRunner

from tecctl import api
from tecctl.cli import app, terminal_help
from tecctl.commands import common
from tecctl.commands.control_setup import SHORT_HEADERS, metrics_table

COMMANDS = [["excite"], ["fit"], ["accept"], ["control"], ["drivers"], ["profiles"],
            ["emulate"], ["tune"], ["deploy"], ["check"], ["ports"], ["report"],
            ["modules"], *([["modules", c] for c in ("list", "show", "retire", "unretire",
                                                   "correct", "export")])]


def help_at_80(monkeypatch: pytest.MonkeyPatch, *cmd: str) -> str:
    monkeypatch.setenv("COLUMNS", "80")
    r = CliRunner().invoke(app, [*cmd, "--help"])
    assert r.exit_code == 0, r.output
    return r.stdout


@pytest.mark.parametrize("cmd", COMMANDS, ids=" ".join)
def test_help_has_an_example_and_no_type_noise(cmd: list[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    text = help_at_80(monkeypatch, *cmd)
    assert "<bool>" not in text and "<list[" not in text
    assert "Example: tecctl " + " ".join(cmd) in " ".join(text.split())
    assert max(len(line) for line in text.splitlines()) <= 80


def test_docstrings_wrap_at_the_terminal_not_at_the_source(
        monkeypatch: pytest.MonkeyPatch) -> None:
    text = help_at_80(monkeypatch, "fit")
    lines = [ln.strip() for ln in text.splitlines()]
    # the source breaks after "the"; rewrapped as one paragraph the sentence runs on
    assert any("fixed seed; the validation 20 %" in ln for ln in lines), text
    assert terminal_help("One\n    two.\n\n    Three\n    four.") == "One two.\n\nThree four."
    assert terminal_help("Lead.\n\n\b\nkeep\nlines") == "Lead.\n\nkeep\nlines"


def test_help_documents_arxk_pid_and_the_fault_syntax(monkeypatch: pytest.MonkeyPatch) -> None:
    def flat(cmd: str) -> str:  # the help as one line, without the panels' borders
        return " ".join(help_at_80(monkeypatch, cmd).replace("│", " ").split())

    control = flat("control")
    assert "arxk+pid" in control and "--force-model" in control
    emulate = flat("emulate")
    assert "NAME[@N|@Ts][+]" in emulate  # the brackets survive rich markup
    assert "@N fires once at the N-th request" in emulate and "trailing +" in emulate


def test_the_metrics_table_fits_80_columns() -> None:
    keys = list(SHORT_HEADERS)
    rows = {name: {k: 1234.5678 if i % 2 else 12.3456 for i, k in enumerate(keys)}
            for name in ("autotuned-pid+ukf", "arxk+pid+ukf", "mpc+ukf", "pid")}
    console = Console(width=80, record=True, color_system=None)
    console.print(metrics_table("disturbance — a step and a current pulse", rows))
    text = console.export_text()
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 80
    header = next(ln for ln in text.splitlines() if "controller" in ln)
    assert all(SHORT_HEADERS[k] in header for k in keys)
    assert "autotuned-pid+ukf" in text and "1235" in text and "12.35" in text
    assert "SS steady-state error" in text and "t±10 settling into ±10 mK" in text  # legend


def test_cli_tables_are_not_cut_at_80_columns(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(common.out_console, "width", 80)
    runner = CliRunner()
    scen = tmp_path / "s.toml"
    scen.write_text('name = "s"\ndescription = "a short step"\nduration = 2.0\n'
                    'initial_tc = 25.0\nsetpoints = [[0.0, 25.0], [0.5, 25.5]]\n')
    for args in (["drivers"], ["profiles"],
                 ["control", "--compare", "pid,is-pid", "-s", str(scen)]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
        assert "…" not in r.stdout, r.stdout
        assert max(len(line) for line in r.stdout.splitlines()) <= 80


def test_progress_comes_from_the_relay_test_and_the_checks(tmp_path: Path) -> None:
    seen: dict[str, list[float]] = {}
    api.tune(api.driver("sim", module="SN0003"), tmp_path / "g.json", search=False,
             preroll=0, record=None, phase_progress=lambda p, f: seen.setdefault(p, []).append(f))
    assert {"relay test 1/2", "relay test 2/2", "closed-loop check, try 1"} <= set(seen)
    for fractions in seen.values():
        assert fractions == sorted(fractions) and fractions[0] >= 0.0 and fractions[-1] <= 1.0
    assert len(seen["relay test 1/2"]) > 3  # it moves while the test runs, not once at the end


def _greybox_fractions(tmp_path: Path, duration: float) -> tuple[list[float], object]:
    sweep = api.sweep("sim", "calibration-small", tmp_path / "log", duration=duration,
                      record=None)
    seen: list[tuple[str, float]] = []
    fit = api.fit(sweep.path, tmp_path / "m", "20%", accept="none", record=None,
                  progress=lambda s, f: seen.append((s, f)))
    return [f for s, f in seen if s == "greybox"], fit


def test_the_fit_shows_the_greybox_search_steps(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """The wiring, without the identification's seconds: the search's steps (as
    tecctl.estimate.search reports them) move the fit's one greybox row forward."""
    import tecctl.estimate.greybox as greybox

    def steps_then_fail(*args: object, progress: object = None, **kw: object) -> object:
        assert callable(progress)
        for step, f in (("screen", 0.5), ("screen", 1.0), ("refine", 0.5), ("refine", 1.0),
                        ("fallback", 0.0), ("analysis", 0.0), ("done", 1.0)):
            progress(step, f)
        raise ValueError("stopped by the test")

    monkeypatch.setattr(greybox, "identify", steps_then_fail)
    fractions, fit = _greybox_fractions(tmp_path, 300)
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    assert len({round(f, 3) for f in fractions}) >= 5
    assert any("grey-box identification failed" in w for w in fit.warnings)  # type: ignore[attr-defined]


@pytest.mark.slow
def test_progress_comes_from_the_greybox_identification(tmp_path: Path) -> None:
    fractions, _ = _greybox_fractions(tmp_path, 600)
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert len({round(f, 3) for f in fractions}) > 3  # steps inside the identification


def test_no_progress_with_json_or_off_a_terminal(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["tune", "-m", "SN0003", "-o", str(tmp_path / "g.json"),
                                 "--search-evals", "4", "--preroll", "0", "--json"])
    assert r.exit_code == 0, r.output
    assert "━" not in r.stderr and "gain search" not in r.stderr
    assert json.loads(r.stdout)["gains"] == str(tmp_path / "g.json")


STEP10 = ('name = "step10"\ndescription = "a 10 s step"\nduration = 10.0\ninitial_tc = 25.0\n'
          'setpoints = [[0.0, 25.0], [1.0, 26.0]]\n')


def test_progress_comes_from_the_tune_before_a_control_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`control -c autotuned-pid` without --gains tunes first (a minute or more on a board):
    the relay test, each closed-loop check and the gain search report as `tune`'s do."""
    import tecctl.control.gainsearch as gainsearch

    real = gainsearch.search_gains

    def four_trials(*args: object, max_evals: int = 0, **kw: object) -> object:
        return real(*args, max_evals=4, **kw)  # type: ignore[arg-type]  # the wiring, not 150

    monkeypatch.setattr(gainsearch, "search_gains", four_trials)
    scen = tmp_path / "step10.toml"
    scen.write_text(STEP10)
    seen: dict[str, list[float]] = {}
    run = api.control(api.driver("sim", module="SN0007"), "autotuned-pid", str(scen),
                      record=None, say=lambda line: None,
                      tune_progress=lambda p, f: seen.setdefault(p, []).append(f))
    assert run.rows["autotuned-pid"]["status"] == "ok"
    assert {"relay test 1/2", "relay test 2/2", "closed-loop check, try 1",
            "closed-loop gain search"} <= set(seen)
    for fractions in seen.values():
        assert fractions == sorted(fractions) and fractions[0] >= 0.0 and fractions[-1] <= 1.0
    assert len(seen["relay test 1/2"]) > 3 and len(seen["closed-loop check, try 1"]) > 3
    assert seen["closed-loop gain search"] == [0.25, 0.5, 0.75, 1.0]  # one step per trial


def test_control_and_accept_pass_progress_on_a_terminal_only(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The commands hand the library a progress callable on a terminal, None with --json or
    off a terminal (what is drawn is rich's business)."""
    import tecctl.acceptance as acceptance
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.errors import ConfigError

    given: list[object] = []

    def stop_control(*args: object, tune_progress: object = None, **kw: object) -> None:
        given.append(tune_progress)
        raise ConfigError("stopped by the test")

    def stop_accept(*args: object, progress: object = None, **kw: object) -> None:
        given.append(progress)
        raise ConfigError("stopped by the test")

    monkeypatch.setattr(api, "control", stop_control)
    monkeypatch.setattr(acceptance, "evaluate", stop_accept)
    log = simulated_sweep("paper", "SN0008", tmp_path / "s", duration=20).path
    runner = CliRunner()
    for terminal in (False, True):
        monkeypatch.setattr(common.err_console, "_force_terminal", terminal)
        for cmd in (["control", "-c", "autotuned-pid"],
                    ["accept", str(log), "--accept", "paper"]):
            for extra in ([], ["--json"]):
                given.clear()
                r = runner.invoke(app, [*cmd, *extra])
                assert r.exit_code == 2 and "stopped by the test" in r.stderr, r.output
                (progress,) = given
                assert callable(progress) == (terminal and not extra), (cmd, extra, terminal)
