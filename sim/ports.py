"""Free loopback ports for the processes a simulated mission starts. Runs in the caller's thread.

By default the kernel picks: bind port 0, read the number, close. A small race remains until
the process that will use the port binds it. Several missions started at once on one machine
(parallel test workers, a batch of scenarios) widen that race, so ``FLIGHTD_PORT_RANGE=LO-HI``
confines this process's picks to ports LO..HI, handed out in order from a start that differs
per process and never twice by the same process. Give concurrent runs disjoint ranges, and
keep them below the kernel's ephemeral range (``/proc/sys/net/ipv4/ip_local_port_range``,
usually from 32768), where the kernel itself never hands a port out.
"""

from __future__ import annotations

import os
import socket
import threading

__all__ = ["ENV", "PortRangeError", "free_port", "port_range"]

#: the environment variable holding ``LO-HI``
ENV = "FLIGHTD_PORT_RANGE"
LOOPBACK = "127.0.0.1"

_lock = threading.Lock()
_handed: set[tuple[int, int]] = set()
_cursor: dict[tuple[int, int], int] = {}


class PortRangeError(ValueError):
    """``FLIGHTD_PORT_RANGE`` is malformed or exhausted; ``reason`` says which."""

    def __init__(self, reason: str):
        super().__init__(f"{ENV}: {reason}")
        self.reason = reason


def port_range(text: str | None = None) -> tuple[int, int] | None:
    """``(lo, hi)`` from ``text`` (default: the environment), inclusive; None when unset."""
    text = os.environ.get(ENV, "") if text is None else text
    text = text.strip()
    if not text:
        return None
    lo_s, sep, hi_s = text.partition("-")
    try:
        lo, hi = int(lo_s), int(hi_s)
    except ValueError:
        raise PortRangeError(f"{text!r} is not LO-HI (two port numbers)") from None
    if not sep or not (1024 <= lo <= hi <= 65535):
        raise PortRangeError(f"{text!r} must be LO-HI with 1024 <= LO <= HI <= 65535")
    return lo, hi


def _bindable(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A ``kind`` (SOCK_STREAM / SOCK_DGRAM) port on 127.0.0.1 that was free a moment ago.

    Raises :class:`PortRangeError` when ``FLIGHTD_PORT_RANGE`` is malformed or has no free
    port left for this process."""
    rng = port_range()
    if rng is None:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind((LOOPBACK, 0))
            return s.getsockname()[1]
    lo, hi = rng
    size = hi - lo + 1
    with _lock:
        # a start that differs per process, so that a process and the ones it starts (which
        # inherit the range) do not walk the same ports
        start = _cursor.get(rng, (os.getpid() * 7919) % size)
        for k in range(size):
            port = lo + (start + k) % size
            if (kind, port) in _handed or not _bindable(kind, port):
                continue
            _handed.add((kind, port))
            _cursor[rng] = (port - lo + 1) % size
            return port
    raise PortRangeError(f"no free {'UDP' if kind == socket.SOCK_DGRAM else 'TCP'} port left in {lo}-{hi}")
