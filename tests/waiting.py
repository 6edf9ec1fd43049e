"""Waiting in tests for something another process or thread does (a journal line, the
rig's watchdog): polled, bounded, and a failure that says what never happened."""

import time


def wait_for(pred, timeout_s: float, what: str):
    """``pred()``'s first truthy value within ``timeout_s`` (s), polled every 20 ms;
    AssertionError naming ``what`` when it never comes."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")
