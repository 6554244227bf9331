"""Fixtures of the console tests: a session on the real console config, shrunk, and a real
``retnav-console`` process on a free loopback port."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from retnav.console.config import load_console
from retnav.console.server import free_port
from retnav.console.session import ConsoleSession

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def session(tmp_path: Path) -> Iterator[ConsoleSession]:
    """A started session on the intact eye with the oracle, stepping in real time."""
    overrides = [f"output_dir={tmp_path / 'console'}", "geometry.n_boot=8"]
    s = ConsoleSession(load_console(overrides), overrides)
    s.start()
    yield s
    s.close()
    assert not s.alive


def wait_for(cond, timeout_s: float, what: str, every_s: float = 0.05):
    """Poll ``cond()`` until it returns something truthy; fail naming ``what``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        out = cond()
        if out:
            return out
        time.sleep(every_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


class ConsoleProcess:
    """``python -m retnav.console.server`` as a user starts it (Ctrl-C = SIGINT)."""

    def __init__(self, out_dir: Path, *overrides: str) -> None:
        self.port = free_port("127.0.0.1")
        cmd = [sys.executable, "-m", "retnav.console.server", f"port={self.port}",
               f"output_dir={out_dir}", "geometry.n_boot=8", *overrides]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            line = self.proc.stdout.readline()
            if not line:
                if self.proc.poll() is not None:
                    break
                continue
            self.lines.append(line)
            m = re.search(r"http://([\d.]+):(\d+)/", line)
            if m:
                self.url = m.group(0)
                break
        else:
            self.kill()
            pytest.fail("retnav-console printed no URL within 120 s:\n" + "".join(self.lines))
        if not hasattr(self, "url"):
            pytest.fail("retnav-console exited:\n" + "".join(self.lines))
        self._wait_listening()

    def _wait_listening(self) -> None:
        import httpx

        def up() -> bool:
            try:
                return httpx.get(self.url + "api/state", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 60, "the console's server to answer")

    def interrupt(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C; the exit status, after the rest of its output is read."""
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=timeout_s)
        self.lines.append(out)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


@pytest.fixture
def console_process(tmp_path: Path) -> Iterator[ConsoleProcess]:
    p = ConsoleProcess(tmp_path / "console")
    yield p
    p.kill()
