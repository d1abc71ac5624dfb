"""Issue 18: exit codes a line can trust. The README's table is tecctl.errors.EXIT_CODES, every
code a command raises is in it, and a REJECTED module exits 6 from `fit`, a `fit` batch and
`accept`, with and without --json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

import tecctl.errors as errors
from tecctl.cli import app
from tecctl.commands.common import INTERRUPT_EXIT, SIGNAL_EXITS
from tecctl.commands.fitbatch import BATCH_FAILED_EXIT
from tecctl.errors import EXIT_CODES, EXIT_REJECTED, TecctlError, exit_code_table

README = Path(__file__).resolve().parents[1] / "README.md"


def _subclasses(cls: type) -> list[type]:
    out = [cls]
    for sub in cls.__subclasses__():
        out += _subclasses(sub)
    return out


def test_the_readme_table_is_the_generated_one() -> None:
    text = README.read_text()
    m = re.search(r"<!-- exit-codes:[^>]*-->\n(.*?)<!-- /exit-codes -->", text, re.S)
    assert m, "README lost its exit-code table"
    assert m.group(1) == exit_code_table(), "README's table drifted: paste exit_code_table()"


def test_every_code_the_commands_use_is_documented() -> None:
    import tecctl.commands  # noqa: F401  every error class is defined by now

    used = {0, BATCH_FAILED_EXIT, INTERRUPT_EXIT, *SIGNAL_EXITS.values(),
            *errors.VERDICT_EXIT.values(),
            *(c.exit_code for c in _subclasses(TecctlError))}
    constants = {v for k, v in vars(errors).items() if k.startswith("EXIT_") and isinstance(v, int)}
    assert used | constants == set(EXIT_CODES), "a code without a row, or a row nothing uses"
    assert len(set(errors.VERDICT_EXIT.values()) - {0}) == 3  # three distinct "not accepted"


# ----------------------------------------------------------------- a rejected module exits 6
@pytest.fixture(scope="module")
def broken(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A sweep of a module whose TEC has twice its resistance: `paper` rejects it."""
    log = tmp_path_factory.mktemp("broken") / "SN-BAD"
    r = CliRunner().invoke(app, ["excite", "--module", "SN-BAD", "--defect", "high-r",
                                 "--duration", "400", "--out", str(log), "--json"])
    assert r.exit_code == 0, r.output
    return log


FIT = ["--model", "arx", "--no-greybox", "--accept", "paper"]


@pytest.mark.parametrize("json_out", [False, True])
def test_fit_exits_rejected(broken: Path, tmp_path: Path, json_out: bool) -> None:
    args = ["fit", str(broken), "--out", str(tmp_path / "m"), *FIT]
    r = CliRunner().invoke(app, [*args, "--json"] if json_out else args)
    assert r.exit_code == EXIT_REJECTED, r.output
    if json_out:
        assert json.loads(r.stdout)["acceptance"]["verdict"] == "reject"
    else:
        assert "REJECTED" in r.stdout


@pytest.mark.parametrize("json_out", [False, True])
def test_fit_batch_exits_rejected(broken: Path, tmp_path: Path, json_out: bool) -> None:
    db = tmp_path / "line.db"
    args = ["fit", str(broken), "--out", str(tmp_path / "models"), "--workers", "1", *FIT,
            "--db", str(db)]
    r = CliRunner().invoke(app, [*args, "--json"] if json_out else args)
    assert r.exit_code == EXIT_REJECTED, r.output
    if json_out:
        assert json.loads(r.stdout)["rejected"] == 1
    # run again: the module is current and skipped, and still exits rejected
    again = CliRunner().invoke(app, [*args, "--json"] if json_out else args)
    assert again.exit_code == EXIT_REJECTED, again.output
    if json_out:
        summary = json.loads(again.stdout)
        assert summary["skipped"] == 1 and summary["results"][0]["verdict"] == "reject"


@pytest.mark.parametrize("json_out", [False, True])
def test_accept_exits_rejected(broken: Path, json_out: bool) -> None:
    args = ["accept", str(broken), "--accept", "paper"]
    r = CliRunner().invoke(app, [*args, "--json"] if json_out else args)
    assert r.exit_code == EXIT_REJECTED, r.output
    if json_out:
        assert json.loads(r.stdout)["acceptance"]["verdict"] == "reject"
    else:
        assert "REJECTED" in r.stdout
