"""Fixtures of the console tests: a session on the real console config, shrunk, and a real
``retnav-console`` process on a free loopback port (:mod:`consolehelpers`)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from consolehelpers import ConsoleProcess

from retnav.console.config import load_console
from retnav.console.session import ConsoleSession


@pytest.fixture
def session(tmp_path: Path) -> Iterator[ConsoleSession]:
    """A started session on the intact eye with the oracle, stepping in real time."""
    overrides = [f"output_dir={tmp_path / 'console'}", "geometry.n_boot=8"]
    s = ConsoleSession(load_console(overrides), overrides)
    s.start()
    yield s
    s.close()
    assert not s.alive


@pytest.fixture
def console_process(tmp_path: Path) -> Iterator[ConsoleProcess]:
    p = ConsoleProcess(tmp_path / "console")
    yield p
    p.kill()
