"""Editor test fixtures: headless Chromium via Playwright. Skipped locally when either is missing; under
CI (`$CI` set, `.ci/run` installs Chromium) a missing one fails the run instead of hiding the tests."""

import os
import shutil

import pytest


def chromium_path():
    return os.environ.get("SKETCHER_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


def _unavailable(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"CI must run the browser tests: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def browser():
    """Headless Chromium (Debian's package) through Playwright; skipped when either is missing."""
    try:
        from playwright import sync_api
    except ImportError:
        _unavailable("playwright is not installed (pip install playwright)")
    exe = chromium_path()
    if exe is None:
        _unavailable("no chromium executable (apt-get install -y chromium, or set $SKETCHER_CHROMIUM)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()
