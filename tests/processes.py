"""Process helpers for the tests that check nothing is left running (psutil)."""

from __future__ import annotations

import time

import psutil  # type: ignore[import-untyped]

__all__ = ["gone"]


def gone(pid: int, within_s: float = 10.0) -> bool:
    """True once ``pid`` has exited within the time (a zombie left for an absent reaper counts)."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
