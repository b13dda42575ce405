"""The overlay page in a real headless browser: Debian's ``chromium`` (``/usr/bin/chromium``) driven by
Playwright for Python, never a browser download (``playwright install`` is not used). For the browser test
(tests/overlay), the screenshots in docs/overlay/ (scripts/overlay_screenshots.py) and the page-latency
benchmark (benchmarks/overlay_latency.py). Playwright is a test extra (``pip install -e '.[test]'``).
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["CHROMIUM", "CHROMIUM_FLAGS", "BrowserMissing", "browser_available", "chromium_page"]

#: Debian's chromium package installs the browser here; POWERSVC_CHROMIUM names another one.
CHROMIUM = os.environ.get("POWERSVC_CHROMIUM", "/usr/bin/chromium")
#: A quiet, offline headless Chromium: no GPU, no QUIC, no first-run, update or sync traffic; no sandbox
#: (CI runs as root, where Chromium's sandbox refuses to start).
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")


class BrowserMissing(RuntimeError):
    """No Chromium at /usr/bin/chromium, or Playwright not installed."""


def browser_available() -> None:
    """Raise BrowserMissing (with what to do) unless Chromium and Playwright are there."""
    if not Path(CHROMIUM).exists():
        raise BrowserMissing(f"no Chromium at {CHROMIUM}: `make test` installs Debian's chromium package "
                             "(apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as exc:
        raise BrowserMissing("Playwright for Python is not installed (pip install -e '.[test]')") from exc


@contextlib.contextmanager
def chromium_page(width: int = 1100, height: int = 900) -> Iterator:
    """A Playwright page in a fresh headless Chromium profile (a new --user-data-dir, removed afterwards)."""
    browser_available()
    from playwright.sync_api import sync_playwright

    profile_dir = tempfile.mkdtemp(prefix="powersvc-chromium-")
    try:
        with sync_playwright() as pw:
            # launch_persistent_context is Playwright's way to give Chromium its --user-data-dir
            ctx = pw.chromium.launch_persistent_context(
                profile_dir, executable_path=CHROMIUM, headless=True, args=list(CHROMIUM_FLAGS),
                viewport={"width": width, "height": height})
            try:
                yield ctx.pages[0] if ctx.pages else ctx.new_page()
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile_dir, ignore_errors=True)
