"""Who holds a local port: the process behind a bound UDP or TCP socket (Linux ``/proc``).

Runs on the calling thread (``flightd run`` before it opens anything, ``flightd sim`` before it
starts its processes). A new process must not start on a port that a leftover of an earlier run
still holds: its traffic would go to the leftover (two MAVSDK instances on one UDP port share the
autopilot's datagrams), so the refusal names the leftover to end.

How: ``/proc/net/{udp,udp6,tcp,tcp6}`` list every socket with its local port and inode; every
``/proc/<pid>/fd/*`` that is a socket links to ``socket:[inode]``. Only processes whose ``fd``
directory this user may read are found (one's own, or all as root); a port held by another
user's process is reported without its holder.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from flightd.errors import FlightdError

#: TCP states that hold a port against a new listener (LISTEN, ESTABLISHED and the closing
#: states with a live socket); TIME_WAIT (06) has no inode and no process
_TCP_HOLDING = frozenset({"01", "02", "03", "04", "05", "07", "08", "09", "0A", "0B"})
_SOCKET_RE = re.compile(r"^socket:\[(\d+)\]$")


@dataclass(frozen=True)
class Holder:
    """A process holding a socket: ``pid``, its command line (``cmdline``, arguments joined by
    spaces; "" when unreadable) and the port's protocol (``udp`` / ``tcp``) and number."""

    pid: int
    cmdline: str
    proto: str
    port: int

    def describe(self) -> str:
        return f"{self.proto} port {self.port} is held by pid {self.pid} ({self.cmdline or '?'})"


class PortInUse(FlightdError, OSError):
    """Ports another process holds; ``holders`` names each one found (pid and command line),
    ``ports`` lists every (proto, port) in use, found or not."""

    def __init__(self, ports: list[tuple[str, int]], holders: list[Holder]):
        self.ports = list(ports)
        self.holders = list(holders)
        found = {(h.proto, h.port) for h in holders}
        parts = [h.describe() for h in holders]
        hidden = [(p, n) for p, n in ports if (p, n) not in found]
        parts += [f"{p} port {n} is in use (holder not visible to this user)" for p, n in hidden]
        super().__init__(
            "; ".join(parts) + ": a leftover of an earlier run? end it (kill PID) before starting again"
        )


def _socket_inodes(proto: str, port: int) -> set[int]:
    """Inodes of the sockets bound to local ``port`` (IPv4 and IPv6)."""
    out: set[int] = set()
    for name in (proto, proto + "6"):
        try:
            with open(f"/proc/net/{name}", encoding="ascii", errors="replace") as f:
                lines = f.readlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) < 10:
                continue
            local, state, inode = cols[1], cols[3], cols[9]
            try:
                lport = int(local.rsplit(":", 1)[1], 16)
                ino = int(inode)
            except (IndexError, ValueError):
                continue
            if lport != port or ino == 0:
                continue
            if proto == "tcp" and state not in _TCP_HOLDING:
                continue
            out.add(ino)
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            raw = f.read()
    except OSError:
        return ""
    return " ".join(a.decode("utf-8", "replace") for a in raw.split(b"\0") if a)


def _pids_of(inodes: set[int]) -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        fd_dir = f"/proc/{entry}/fd"
        try:
            fds = os.listdir(fd_dir)
        except OSError:  # gone, or another user's
            continue
        for fd in fds:
            try:
                m = _SOCKET_RE.match(os.readlink(f"{fd_dir}/{fd}"))
            except OSError:
                continue
            if m and int(m.group(1)) in inodes:
                pids.append(int(entry))
                break
    return sorted(pids)


def holders(proto: str, port: int) -> tuple[bool, list[Holder]]:
    """Whether local ``port`` (``proto``: "udp" or "tcp") is in use, and the processes found
    holding it."""
    if proto not in ("udp", "tcp"):
        raise ValueError(f"proto must be 'udp' or 'tcp', got {proto!r}")
    inodes = _socket_inodes(proto, int(port))
    if not inodes:
        return False, []
    return True, [Holder(pid, _cmdline(pid), proto, int(port)) for pid in _pids_of(inodes)]


def check_free(ports: list[tuple[str, int]]) -> None:
    """Raise :class:`PortInUse` when any (proto, port) of ``ports`` is in use, naming holders."""
    busy: list[tuple[str, int]] = []
    found: list[Holder] = []
    for proto, port in ports:
        used, hs = holders(proto, port)
        if used:
            busy.append((proto, port))
            found.extend(hs)
    if busy:
        raise PortInUse(busy, found)
