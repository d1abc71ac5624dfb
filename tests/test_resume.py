"""Issue 18: what a line can rely on from `tecctl excite` — a sweep that never started leaves
nothing behind, and `--resume DIR` continues an interrupted one into the log an uninterrupted
sweep of the same seeded simulated module writes (same rows, same runs)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from test_excite_cli import assert_clean_error
from typer.testing import CliRunner, Result

from tecctl.cli import app
from tecctl.driver import Sample
from tecctl.log import load_log
from tecctl.profiles import load_profile
from tecctl_drivers.sim import SimDriver

SWEEP = ["--profile", "calibration", "--duration", "420", "--module", "SN-R1", "--seed", "7"]


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def excite(runner: CliRunner, *args: str) -> Result:
    return runner.invoke(app, ["excite", *args])


@pytest.fixture
def interrupt_after(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[int | None]]:
    """Set ``[n]``: the simulator's next reads raise KeyboardInterrupt (Ctrl-C) after n of them;
    ``[None]``: no interruption."""
    limit: list[int | None] = [None]
    count = [0]
    orig = SimDriver._read

    def read(self: SimDriver) -> Sample:
        if limit[0] is not None and count[0] >= limit[0]:
            raise KeyboardInterrupt
        count[0] += 1
        return orig(self)

    monkeypatch.setattr(SimDriver, "_read", read)
    yield limit
    limit[0] = None


def run_lengths() -> list[int]:
    prof = load_profile("calibration", seed=7, duration=420, max_current=1.5)
    return [len(r.current) for r in prof.runs]


# ------------------------------------------------------------------------ nothing left behind
def test_a_port_that_does_not_open_leaves_no_directory(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "runs" / "x"
    r = excite(runner, "--driver", "mecom", "--port", str(tmp_path / "no-such-tty"),
               "--out", str(out))
    assert_clean_error(r, 3, "cannot open")
    assert not (tmp_path / "runs").exists()  # nor the parent it made for it
    assert [p.name for p in tmp_path.iterdir()] == []  # no lock file or staging dir either


def test_an_empty_output_stays_empty_and_the_retry_reuses_it(runner: CliRunner,
                                                              tmp_path: Path) -> None:
    out = tmp_path / "x"
    out.mkdir()
    r = excite(runner, "--driver", "mecom", "--port", str(tmp_path / "no-such-tty"),
               "--out", str(out), "--json")
    assert_clean_error(r, 3, "cannot open")
    assert out.is_dir() and list(out.iterdir()) == []
    r = excite(runner, "--profile", "quick", "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    assert load_log(out).meta["complete"] is True


def test_a_failed_start_over_an_old_log_keeps_it(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "x"
    assert excite(runner, "--profile", "quick", "--out", str(out)).exit_code == 0
    before = (out / "samples.csv").read_bytes()
    r = excite(runner, "--driver", "mecom", "--port", str(tmp_path / "no-such-tty"),
               "--out", str(out), "--force")
    assert_clean_error(r, 3, "cannot open")
    assert (out / "samples.csv").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]  # no .incomplete-* beside it


# --------------------------------------------------------------------------------- resume
@pytest.fixture
def uninterrupted(runner: CliRunner, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("full") / "log"
    r = excite(runner, *SWEEP, "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    return out


def assert_same_log(a: Path, b: Path) -> None:
    la, lb = load_log(a), load_log(b)
    assert list(la.data) == list(lb.data)
    for col in la.data:
        np.testing.assert_array_equal(la.data[col], lb.data[col], err_msg=col)
    strip = ("run", "n_samples")
    assert ([{k: v for k, v in x.items() if k not in strip} for x in la.meta["runs"]]
            == [{k: v for k, v in x.items() if k not in strip} for x in lb.meta["runs"]])
    assert [x["n_samples"] for x in la.meta["runs"]] == [x["n_samples"] for x in lb.meta["runs"]]
    assert la.meta["n_samples"] == lb.meta["n_samples"]


@pytest.mark.parametrize("where", ["run-boundary", "mid-run"])
def test_resume_gives_the_uninterrupted_log(runner: CliRunner, tmp_path: Path, where: str,
                                            uninterrupted: Path,
                                            interrupt_after: list[int | None]) -> None:
    lengths = run_lengths()
    assert len(lengths) >= 4
    whole = 2
    # at a boundary: Ctrl-C at the first read of run 2; mid-run: 100 samples into run 2
    interrupt_after[0] = sum(lengths[:whole]) + (0 if where == "run-boundary" else 100)
    out = tmp_path / "log"
    r = excite(runner, *SWEEP, "--out", str(out))
    assert r.exit_code == 130, r.output
    assert f"excite --resume {out}" in r.stderr
    with pytest.raises(Exception, match=r"incomplete log .*tecctl excite --resume"):
        load_log(out)
    interrupt_after[0] = None
    r = excite(runner, *SWEEP, "--resume", str(out), "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["resumed_after_runs"] == whole
    assert summary["samples"] == sum(lengths[whole:])
    assert_same_log(uninterrupted, out)
    meta = load_log(out).meta
    assert meta["complete"] is True and meta["end_reason"] == "completed"
    [resumed] = meta["resumed"]
    assert resumed["after_runs"] == whole
    assert resumed["dropped_samples"] == (0 if where == "run-boundary" else 100)
    assert (out / "samples.csv").read_bytes() == (uninterrupted / "samples.csv").read_bytes()


def test_resume_twice(runner: CliRunner, tmp_path: Path, uninterrupted: Path,
                      interrupt_after: list[int | None]) -> None:
    lengths = run_lengths()
    out = tmp_path / "log"
    interrupt_after[0] = lengths[0] + 5
    assert excite(runner, *SWEEP, "--out", str(out)).exit_code == 130
    # the count goes on over every read: the resumed simulator replays run 0 unlogged, then
    # runs 1 and 2 whole and 7 samples of run 3
    interrupt_after[0] = lengths[0] + 5 + sum(lengths[:3]) + 7
    assert excite(runner, *SWEEP, "--resume", str(out)).exit_code == 130
    interrupt_after[0] = None
    r = excite(runner, *SWEEP, "--resume", str(out))
    assert r.exit_code == 0, r.output
    assert_same_log(uninterrupted, out)
    assert [x["after_runs"] for x in load_log(out).meta["resumed"]] == [1, 3]


def test_a_whole_log_never_closed_is_closed(runner: CliRunner, tmp_path: Path,
                                             uninterrupted: Path) -> None:
    """Every run on disk but meta.json not closed (killed in the last moment): the resume runs
    nothing and closes the log."""
    out = tmp_path / "log"
    out.mkdir()
    for name in ("samples.csv", "meta.json", ".tecctl-output"):
        (out / name).write_bytes((uninterrupted / name).read_bytes())
    meta = json.loads((out / "meta.json").read_text())
    meta.update(complete=False, end_reason="in progress")
    meta.pop("finished")
    (out / "meta.json").write_text(json.dumps(meta))
    r = excite(runner, *SWEEP, "--resume", str(out), "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"] == 0
    assert_same_log(uninterrupted, out)


def test_resume_refuses_another_sweep(runner: CliRunner, tmp_path: Path,
                                      interrupt_after: list[int | None]) -> None:
    out = tmp_path / "log"
    interrupt_after[0] = 50
    assert excite(runner, *SWEEP, "--out", str(out)).exit_code == 130
    interrupt_after[0] = None
    before = (out / "samples.csv").read_bytes()
    other_module = [*SWEEP[:5], "SN-R2", *SWEEP[6:]]
    r = excite(runner, *other_module, "--resume", str(out))
    assert_clean_error(r, 2, "swept with module 'SN-R1', this command gives 'SN-R2'")
    r = excite(runner, "--profile", "sine", "--module", "SN-R1", "--resume", str(out))
    assert_clean_error(r, 2, "swept with profile 'calibration'")
    r = excite(runner, *SWEEP[:-1], "8", "--resume", str(out))
    assert_clean_error(r, 2, "profile_seed 7")
    r = excite(runner, *SWEEP, "--resume", str(out), "--current-limit", "1.0")
    assert_clean_error(r, 2, "swept with limits")
    assert (out / "samples.csv").read_bytes() == before  # a refusal changes nothing


def test_resume_refuses_a_complete_log_and_a_non_log(runner: CliRunner, tmp_path: Path,
                                                     uninterrupted: Path) -> None:
    assert_clean_error(excite(runner, *SWEEP, "--resume", str(uninterrupted)), 2,
                       "the sweep is complete; nothing to resume")
    (tmp_path / "empty").mkdir()
    assert_clean_error(excite(runner, *SWEEP, "--resume", str(tmp_path / "empty")), 2,
                       "not a tecctl log")
    assert_clean_error(excite(runner, *SWEEP, "--resume", str(tmp_path / "empty"),
                              "--out", str(tmp_path / "other")), 2, "give one of them")
    assert_clean_error(excite(runner, *SWEEP), 2, "give --out DIR")


def test_the_resumed_log_fits_as_one(runner: CliRunner, tmp_path: Path,
                                     interrupt_after: list[int | None]) -> None:
    out = tmp_path / "log"
    interrupt_after[0] = run_lengths()[0] + 40
    assert excite(runner, *SWEEP, "--out", str(out)).exit_code == 130
    interrupt_after[0] = None
    assert excite(runner, *SWEEP, "--resume", str(out)).exit_code == 0
    r = runner.invoke(app, ["fit", str(out), "--out", str(tmp_path / "model"), "--model", "arx",
                            "--no-greybox", "--json"])
    assert r.exit_code == 0, r.output
    fitted = json.loads(r.stdout)
    assert fitted["models"]["arx"]["metrics"]["r2"] > 0.5
