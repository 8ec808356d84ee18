"""Fixtures for the real-browser tests: the system chromium driven by Playwright, servers as processes.

The tests skip with the reason when /usr/bin/chromium or the playwright package is absent (``.ci/run``
installs Debian's chromium). Playwright never downloads a browser here: ``executable_path`` points at
the system one, with a fresh profile directory per test module.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1100, "height": 750}
ARTIFACTS = ROOT / "test-artifacts"
MAX_OUTPUT_LINES = 2000
START_TIMEOUT_S = 180.0   # a first daemon start may compile numba kernels on a loaded machine


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A Playwright browser context on the system chromium (module-scoped: one browser per file)."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent: install Debian's chromium (.ci/run does) to run the browser tests")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport=VIEWPORT, device_scale_factor=1,
        )
        try:
            yield context
        finally:
            context.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    p = browser.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda exc: errors.append(str(exc)))
    p.page_errors = errors
    try:
        yield p
    finally:
        p.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


class ServerProcess:
    """A vststream command as a subprocess that prints ``open http://HOST:PORT/`` when ready."""

    def __init__(self, argv: list[str], *, ready_words: str = "http://") -> None:
        self.argv = argv
        self.ready_words = ready_words
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""
        self.output: list[str] = []
        self._ready = False

    def start(self) -> ServerProcess:
        self.proc = subprocess.Popen([sys.executable, "-m", "vststream", *self.argv], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        lines: queue.Queue[str | None] = queue.Queue()
        # one thread drains the pipe for the whole life of the process (a full pipe would block it)
        threading.Thread(target=self._drain, args=(self.proc, lines), name="server-output", daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.5)
            except queue.Empty:
                continue
            if line is None:
                break
            if self.ready_words in line:
                word = next(w for w in line.split() if w.startswith(("http://", "ws://")))
                self.url = word.replace("ws://", "http://").rstrip(".,;")
                if not self.url.endswith("/"):
                    self.url += "/"
                self._ready = True
                return self
        self.stop()
        raise AssertionError(f"{self.argv} did not become ready: {''.join(self.output)}")

    def _drain(self, proc: subprocess.Popen[str], lines: queue.Queue[str | None]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if len(self.output) < MAX_OUTPUT_LINES:
                self.output.append(line)
            if not self._ready:
                lines.put(line)
        lines.put(None)

    @property
    def port(self) -> int:
        return int(self.url.rstrip("/").rsplit(":", 1)[1])

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=20)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


@pytest.fixture
def processes() -> Iterator[list[ServerProcess]]:
    """Servers a test starts; all stopped at the end whatever happens."""
    started: list[ServerProcess] = []
    try:
        yield started
    finally:
        for p in started:
            p.stop()
