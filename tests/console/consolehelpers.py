"""Helpers of the console tests (imported by name, not through ``conftest``, whose module
name another test folder's conftest can take first): polling, and a real ``retnav-console``
process on a free loopback port."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from retnav.console.server import free_port

ROOT = Path(__file__).resolve().parents[2]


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
    """``python -m retnav.console.server`` as a user starts it (Ctrl-C = SIGINT). A thread
    drains its output all along (a full pipe would stall the server)."""

    def __init__(self, out_dir: Path, *overrides: str) -> None:
        self.port = free_port("127.0.0.1")
        cmd = [sys.executable, "-m", "retnav.console.server", f"port={self.port}",
               f"output_dir={out_dir}", "geometry.n_boot=8", *overrides]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

        def url() -> str | None:
            if self.proc.poll() is not None:
                pytest.fail("retnav-console exited:\n" + "".join(self.lines))
            m = re.search(r"http://[\d.]+:\d+/", "".join(self.lines))
            return m.group(0) if m else None

        self.url = wait_for(url, 120, "retnav-console to print its URL")
        self._wait_listening()

    def _drain(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def _wait_listening(self) -> None:
        import httpx

        def up() -> bool:
            try:
                return httpx.get(self.url + "api/state", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 60, "the console's server to answer")

    def interrupt(self, timeout_s: float = 20.0) -> int:
        """Ctrl-C; the exit status, once its output is all read."""
        self.proc.send_signal(signal.SIGINT)
        rc = self.proc.wait(timeout=timeout_s)
        self._reader.join(5)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
