"""Debian's headless Chromium loading a page served on localhost, as the page tests use it."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

#: Set by .ci/run, where Chromium is installed: the browser tests must run there.
NEED_BROWSER = "NEED_CHROMIUM"
#: No background connections: this machine's network is closed.
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
#: Virtual time given to the page's script (ms): several of its one-second refreshes.
BUDGET_MS = 5000


def chromium() -> str:
    """The browser's path; the test is skipped without one, unless CI said it must run."""
    found = shutil.which("chromium")
    if found is None:
        if os.environ.get(NEED_BROWSER):
            pytest.fail(f"{NEED_BROWSER} is set but chromium is not installed")
        pytest.skip("chromium is not installed (.ci/run installs it)")
    return found


def start_render(url: str, profile: Path) -> subprocess.Popen[str]:
    """Chromium dumping the DOM of ``url`` after its scripts ran (read its stdout)."""
    command = [chromium(), *FLAGS, f"--user-data-dir={profile}"]
    command += [f"--virtual-time-budget={BUDGET_MS}", "--dump-dom", url]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def render(url: str, profile: Path) -> str:
    proc = start_render(url, profile)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    return out
