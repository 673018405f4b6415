"""What every benchmark records about the machine it ran on, and a process's memory. Runs in
the benchmark's main thread; imported by the scripts of this folder as ``_host``."""

from __future__ import annotations

import math
import os
import platform


def cpu_model() -> str:
    """The CPU's name as /proc/cpuinfo gives it ("unknown" elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def machine(extra: str = "") -> str:
    """``nproc, CPU, Python[, extra], load average``: one line for a result's header."""
    more = f", {extra}" if extra else ""
    return (
        f"nproc {os.cpu_count()}, CPU {cpu_model()}, Python {platform.python_version()}{more}, "
        f"load average {', '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` [MB] from /proc (NaN when it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan
