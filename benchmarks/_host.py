"""What every benchmark records about the machine it ran on, and a process's memory. Runs in
the benchmark's main thread; imported by the scripts of this folder as ``_host``."""

from __future__ import annotations

import math
import os
import platform
import re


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


def children(parent_pid: int) -> list[int]:
    """Pids whose parent is ``parent_pid`` (a scan of /proc)."""
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == parent_pid:
            out.append(int(name))
    return out


def cmdline(pid: int) -> list[str]:
    """``pid``'s argv ([] when it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return []


def process_name(argv: list[str]) -> str | None:
    """``uav<id>`` for a daemon (its config file is ``uav<id>.yaml``), ``sim`` for the simulator."""
    if "flightd.cli" in argv and "run" in argv:
        for a in argv:
            m = re.search(r"uav(\d+)\.yaml$", a)
            if m:
                return f"uav{m.group(1)}"
    if "sim.cli" in argv:
        return "sim"
    return None
