"""A real headless Chromium for the twin view's browser tests and screenshots: Debian's chromium and its driver.

No browser is downloaded: selenium is pointed at /usr/bin/chromium and /usr/bin/chromedriver (or $CHROMIUM,
$CHROMEDRIVER), with the flags that work in a container without a sandbox or GPU and a fresh profile each time.
`missing()` says why a browser cannot be had, so that a test can skip with that reason.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import tempfile
from typing import Any

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--hide-scrollbars")


def _binary(env: str, *names: str) -> str | None:
    """The executable named by $env, else the first of names on PATH or in /usr/bin."""
    if os.environ.get(env):
        return os.environ[env] if os.access(os.environ[env], os.X_OK) else None
    for n in names:
        found = shutil.which(n) or (f"/usr/bin/{n}" if os.access(f"/usr/bin/{n}", os.X_OK) else None)
        if found:
            return found
    return None


def missing() -> str | None:
    """Why no headless Chromium can be driven here (None: it can)."""
    if importlib.util.find_spec("selenium") is None:
        return "selenium is not installed (pip install -e '.[test]')"
    if _binary("CHROMIUM", "chromium", "chromium-browser") is None:
        return "no chromium (apt-get install chromium chromium-driver; .ci/run does it as root)"
    if _binary("CHROMEDRIVER", "chromedriver") is None:
        return "no chromedriver (apt-get install chromium-driver)"
    return None


def chromium(width: int = 1400, height: int = 1000) -> Any:
    """A selenium WebDriver on a fresh headless Chromium profile (the caller quits it)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    why = missing()
    if why:
        raise RuntimeError(why)
    opts = webdriver.ChromeOptions()
    opts.binary_location = _binary("CHROMIUM", "chromium", "chromium-browser")  # type: ignore[assignment]
    for flag in CHROMIUM_FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--window-size={width},{height}")
    opts.add_argument(f"--user-data-dir={tempfile.mkdtemp(prefix='lp19-chromium-')}")
    service = Service(executable_path=_binary("CHROMEDRIVER", "chromedriver"))
    return webdriver.Chrome(service=service, options=opts)
