"""End to end in a real headless browser: ``instructmpc console`` in a subprocess (uvicorn on a
free loopback port, bundled model), Debian's chromium driven by selenium.

The page loads and goes live, a typed instruction becomes the context in force, the probability
bars move, ``<script>`` text is shown as characters and never runs, and Ctrl-C (SIGINT) stops
the console cleanly. Skipped only outside CI when chromium / chromedriver / selenium are missing
(``make browser`` installs them); under ``CI`` a missing browser fails the test.

Set ``CONSOLE_SCREENSHOT=path.png`` to save a screenshot of the page at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.helpers.deps import unavailable

pytestmark = [pytest.mark.browser, pytest.mark.model]  # the console in the subprocess loads the model

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")


def _require_browser() -> None:
    missing = [name for name, path in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER)) if path is None]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium")
    if missing:
        unavailable(f"{missing} are not installed (make browser; selenium is in the test extra)")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _get(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def _until(pred: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        try:
            v = pred()
        except Exception:
            v = None
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.fixture
def console_server(tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[bytes], Path, Path]]:
    _require_browser()
    port = _free_port()
    run_dir = tmp_path / "run"
    log = tmp_path / "console.log"
    cmd = [sys.executable, "-m", "instructmpc", "console", "--port", str(port), "--run-dir", str(run_dir),
           "--rate", "10", "--seed", "5", "--log-level", "warning"]  # fmt: skip
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    base = f"http://127.0.0.1:{port}"
    try:
        _until(
            lambda: proc.poll() is not None or _get(f"{base}/api/health")["status"] != "loading",
            150,
            "the model to load",
        )
        assert proc.poll() is None, log.read_text()
        yield base, proc, run_dir, log
    finally:
        if proc.poll() is None:
            proc.kill()  # only if the test failed before its own SIGINT
            proc.wait(30)


def test_console_in_a_real_browser(
    console_server: tuple[str, subprocess.Popen[bytes], Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    base, proc, run_dir, log = console_server
    monkeypatch.setenv("SE_OFFLINE", "true")  # selenium-manager must not try to download anything
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1440,1080",
                "--disable-extensions", "--no-first-run"):  # fmt: skip
        opts.add_argument(arg)
    browser = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)
    try:
        browser.set_page_load_timeout(30)
        browser.get(base + "/")
        assert "InstructMPC" in browser.title
        text_of = lambda css: browser.find_element(By.CSS_SELECTOR, css).text  # noqa: E731
        _until(lambda: text_of("#status") == "RUNNING" or text_of("#status").lower() == "running", 30, "status running")
        _until(lambda: browser.find_element(By.ID, "conn").get_attribute("data-conn") == "live", 20, "the event stream")
        fills = _until(
            lambda: (f := browser.find_elements(By.CSS_SELECTOR, "#bars .bar-fill")) and len(f) == 9 and f, 20, "9 bars"
        )
        names = [f.get_attribute("data-scenario") for f in fills]
        assert names[0] == "calm" and "west" in names

        def bars() -> list[float]:
            return [
                float(f.get_attribute("data-p") or "nan")
                for f in browser.find_elements(By.CSS_SELECTOR, "#bars .bar-fill")
            ]

        p0 = _until(lambda: (b := bars()) and all(v == v for v in b) and b, 20, "bar values")
        step0 = _get(f"{base}/api/state")["steps_total"]
        _until(lambda: _get(f"{base}/api/state")["steps_total"] > step0 + 3, 20, "the loop to step")

        # a typed instruction becomes the context in force, and the bars move
        gust = "Weather radar: a strong gust from the west arrives now."
        box = browser.find_element(By.ID, "instruction")
        box.send_keys(gust)
        box.send_keys(Keys.ENTER)
        _until(lambda: text_of("#context") == gust, 20, "the instruction as context")
        assert text_of("#context-source") == "operator"
        p1 = _until(
            lambda: (b := bars()) and max(abs(a - c) for a, c in zip(b, p0, strict=True)) > 1e-4 and b,
            20,
            "the bars to change",
        )
        assert abs(sum(p1) - 1.0) < 1e-3
        assert _get(f"{base}/api/state")["context"] == gust

        # markup in an instruction is shown as characters and never executes
        evil = '<script>window.__xss = 1</script><img src=x onerror="window.__xss = 2"><b>bold</b>'
        box.send_keys(evil)
        browser.find_element(By.ID, "send").click()
        _until(lambda: text_of("#context") == evil, 20, "the markup shown as text")
        newest = browser.find_elements(By.CSS_SELECTOR, "#history li .text")[0]
        assert newest.text == evil
        assert browser.find_elements(By.CSS_SELECTOR, "#context *, #history script, #history img, #history b") == []
        time.sleep(0.5)
        assert browser.execute_script("return window.__xss === undefined && document.scripts.length === 1")

        # the rate slider's API twin and the learning panel are live
        assert text_of("#pairs").isdigit() and text_of("#rounds").isdigit()
        shot = os.environ.get("CONSOLE_SCREENSHOT")
        if shot:
            browser.save_screenshot(shot)
    finally:
        browser.quit()

    # Ctrl-C: the driver stops, the loop closes, the run directory is consistent
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0, log.read_text()
    out = log.read_text()
    assert "console stopped at episode" in out, out
    saved = json.loads((run_dir / "console.json").read_text())
    assert [h["text"] for h in saved["history"]] == [gust, evil]
    assert (run_dir / "loop.json").is_file()
