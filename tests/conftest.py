"""Shared test set-up: headless EGL rendering for MuJoCo, and a watchdog that turns a hung test into a stack dump.

pytest-timeout (`timeout` in pyproject.toml) needs the interpreter: its thread cannot run while a native call
holds the GIL, and its signal is never handled while the main thread sits in one. faulthandler's watchdog is
a C thread: past the same limit plus a margin it writes every thread's Python stack and exits, so a deadlock
in a binding (librealsense, zenoh, EGL) fails the run with the place it hung instead of stalling CI. pytest
has fd 2 captured by then, so the dump goes to `WATCHDOG_FILE`, which test.sh prints when the run fails.
"""

import faulthandler
import os
import tempfile
from pathlib import Path
from typing import TextIO

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

WATCHDOG_MARGIN_S = float(os.environ.get("SANAV_TEST_WATCHDOG_MARGIN_S", 60.0))
WATCHDOG_FILE = Path(os.environ.get("SANAV_TEST_WATCHDOG_FILE",
                                    Path(tempfile.gettempdir()) / f"sanav-hung-test-{os.getpid()}.txt"))
"""Outside the checkout: a test that clears `.pytest_cache` once took the file with it."""
_watchdog: dict[str, TextIO] = {}


def pytest_sessionstart(session: pytest.Session) -> None:
    WATCHDOG_FILE.parent.mkdir(parents=True, exist_ok=True)
    _watchdog["file"] = WATCHDOG_FILE.open("w")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    file = _watchdog.pop("file", None)
    if file is not None:
        file.close()
        WATCHDOG_FILE.unlink(missing_ok=True)  # a session that ended by itself has no hang to report


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """Arms the watchdog over the test's set-up, call and teardown (a fixture's teardown can hang too)."""
    file = _watchdog.get("file")
    if file is None:
        yield
        return
    limit = float(item.config.getini("timeout") or 0) + WATCHDOG_MARGIN_S
    file.seek(0)
    file.truncate()
    file.write(f"{item.nodeid} ran past {limit:.0f} s; pytest-timeout could not stop it. Every thread's stack:\n")
    file.flush()
    faulthandler.dump_traceback_later(limit, exit=True, file=file)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
