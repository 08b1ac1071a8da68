"""Seconds since the current process started (the wall_s column of metrics)."""

from __future__ import annotations

import os
import time

_IMPORT_TIME = time.time()


def _process_start_time() -> float:
    """Process start as a Unix time: from /proc on Linux, else when qlearn was imported."""
    try:
        with open(f"/proc/{os.getpid()}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 of stat: starttime in clock ticks after boot
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        age = uptime - start_ticks / os.sysconf("SC_CLK_TCK")
        return time.time() - age
    except (OSError, ValueError, IndexError):
        return _IMPORT_TIME


PROCESS_START = _process_start_time()


def process_seconds() -> float:
    """Wall seconds since the process started."""
    return time.time() - PROCESS_START
