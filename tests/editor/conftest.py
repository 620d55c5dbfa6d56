"""Editor test fixtures: headless Chromium via Playwright (skipped when either is missing)."""

import os
import shutil

import pytest


def chromium_path():
    return os.environ.get("SKETCHER_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="session")
def browser():
    """Headless Chromium (Debian's package) through Playwright; skipped when either is missing."""
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (pip install playwright)"
    )
    exe = chromium_path()
    if exe is None:
        pytest.skip("no chromium executable (apt-get install -y chromium, or set $SKETCHER_CHROMIUM)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()
