"""Test helpers: polling with a deadline instead of fixed sleeps (``wait_until``, ``poll``,
``hub_ready``) and the example counts of the hypothesis profiles (``examples``)."""

from __future__ import annotations

import time
from typing import Any, Callable

POLL_S = 0.005


def poll(predicate: Callable[[], Any], timeout: float = 5.0) -> Any:
    """``predicate()``'s first truthy value within ``timeout`` s, else its last (falsy) value."""
    deadline = time.monotonic() + timeout
    while True:
        v = predicate()
        if v or time.monotonic() >= deadline:
            return v
        time.sleep(POLL_S)


def wait_until(predicate: Callable[[], Any], timeout: float = 5.0, what: str = "the condition") -> Any:
    """``predicate()``'s first truthy value; AssertionError naming ``what`` after ``timeout`` s."""
    v = poll(predicate, timeout)
    if not v:
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
    return v


def hub_ready(hub, n: int, channel: str | None = None, timeout: float = 5.0) -> None:
    """Wait until ``n`` raw-mode clients of the hub (on ``channel``) are past their settle delay."""
    if not poll(lambda: hub.ready_clients(channel) >= n, timeout):
        raise AssertionError(f"timed out after {timeout:g} s waiting for {n} settled raw-mode client(s) on the hub "
                             f"(have {hub.ready_clients(channel)})")


def examples(full: int) -> int:
    """A property test's example count: ``full`` under the ``ci`` profile (tests/conftest.py), a tenth
    (at least 20, at most ``full``) under ``dev``."""
    from hypothesis import settings
    scale = settings.default.max_examples / 100
    return full if scale >= 1 else min(full, max(20, round(full * scale)))
