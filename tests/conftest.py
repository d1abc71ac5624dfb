"""Shared fixtures: a pinned, colourless terminal and a clean ``TECCTL_*`` environment, so the CLI
renders the same on every machine and no user setting leaks into a test; and the virtual links
(``script://`` serial ports, the ``tecctl-clocked`` CAN interface) every driver test may use."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

TERMINAL = {"COLUMNS": "120", "LINES": "40", "TERM": "dumb", "NO_COLOR": "1"}
# No test writes a calibration record (./tecctl.db) or runs acceptance unless it asks to
# (tests/test_db.py, tests/test_batch.py pass --db / --accept or set these themselves).
RECORD_OFF = {"TECCTL_DB": "none", "TECCTL_ACCEPT": "none",
              # the CLI fits of the suite run the grey-box search's quick form (narrow candidates
              # only); the search itself is tested by tests/test_greybox.py and the slow
              # tests/test_identify_search.py, which call it directly
              "TECCTL_GREYBOX_SEARCH": "quick",
              # every --json any test prints is checked against its schema (tecctl.outputs)
              "TECCTL_STRICT_JSON": "1"}


def pytest_configure(config: pytest.Config) -> None:
    # tecctl's rich consoles are created when tecctl.commands is first imported, i.e. while the
    # test modules are collected, before any fixture runs: pin their width for the session here.
    os.environ.update(TERMINAL)
    os.environ.update(RECORD_OFF)
    os.environ.pop("FORCE_COLOR", None)


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in list(os.environ):
        if key.startswith("TECCTL_"):
            monkeypatch.delenv(key, raising=False)
    for key, value in {**TERMINAL, **RECORD_OFF}.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("FORCE_COLOR", raising=False)


@pytest.fixture(autouse=True, scope="session")
def _virtual_links() -> Iterator[None]:
    from virtual_boards import virtual_links  # tests/ is on sys.path; imports pyserial, python-can

    with virtual_links():
        yield
