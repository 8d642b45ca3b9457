"""A real headless Chromium for the page tests: Debian's ``chromium`` driven by Playwright.

The browser is the system's (``.ci/run`` installs it with apt-get when it is missing);
Playwright's own browser download is never used. No Chromium is a failure that says what to
install, never a skip.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from gcs.web.screenshot import CHROMIUM_ARGS, BrowserMissingError, chromium_path
from tests.web.helpers import PageWatch


@pytest.fixture(scope="session")
def chromium() -> str:
    try:
        return chromium_path()
    except BrowserMissingError as exc:
        pytest.fail(f"the web tests need a real browser: {exc}", pytrace=False)


@pytest.fixture(scope="module")
def browser(chromium: str) -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the web tests need the playwright package (pip install -e '.[test]')")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def watch(browser: Any) -> Iterator[PageWatch]:
    w = PageWatch(browser)
    yield w
    w.page.close()
