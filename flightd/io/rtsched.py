"""Real-time (SCHED_FIFO) priority for the threads on the control path. Linux only.

The control thread alone at SCHED_FIFO keeps its own period, but a mocap sample reaches it
through Zenoh's threads (``rx-N`` reads the link, ``net-N``/``app-N`` run the runtime): at normal
priority, on a loaded machine, those wake late by several milliseconds, and the sample then
arrives late however punctual the control thread is. :func:`boost_zenoh_threads` gives them a
real-time priority (the daemon: one above the control thread). Zenoh starts its threads lazily
(one ``rx`` per link, as peers connect), so the daemon calls it again from time to time; a
thread already boosted is skipped. :func:`fifo_process` puts a whole process at one priority:
its threads share the GIL, so one left at normal priority can stall a real-time one.

Setting SCHED_FIFO needs ``CAP_SYS_NICE`` or a ``RLIMIT_RTPRIO`` at least as high (systemd:
``LimitRTPRIO=``); ``LimitRTTIME=`` then bounds how long a real-time thread may run without
blocking, so a runaway thread gets SIGXCPU instead of freezing the machine.
"""

from __future__ import annotations

import os

#: The scheduling system calls this module makes (each ``os.<name>`` wraps the call of the same name);
#: systemd/flightd@.service must allow every one of them (tests/test_systemd_unit.py checks it).
SYSCALLS_USED = ("sched_setscheduler", "sched_getscheduler", "sched_getparam", "getpid")

#: name prefixes (``/proc/self/task/N/comm``) of the Zenoh runtime's threads
ZENOH_THREAD_PREFIXES = ("rx-", "tx-", "net-", "app-", "acc-")


class RealtimeError(OSError):
    """SCHED_FIFO was refused; ``reason`` says why (permission, platform)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def set_fifo(priority: int, tid: int = 0) -> None:
    """SCHED_FIFO at ``priority`` (1..99) for thread ``tid`` (0: the calling thread).

    Raises :class:`RealtimeError` naming the cause when the kernel refuses.
    """
    if not 1 <= int(priority) <= 99:
        raise ValueError(f"priority must be 1..99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise RealtimeError("SCHED_FIFO is not available on this platform")
    try:
        os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(int(priority)))
    except PermissionError as exc:
        raise RealtimeError(
            f"SCHED_FIFO {priority} refused ({exc.strerror}): needs CAP_SYS_NICE or LimitRTPRIO>={priority}"
        ) from exc
    except OSError as exc:
        raise RealtimeError(f"SCHED_FIFO {priority} refused: {exc.strerror or exc}") from exc


def fifo_process(priority: int) -> list[str]:
    """SCHED_FIFO ``priority`` for the calling thread and every thread of this process still
    under the normal policy (one started at import time, e.g. a BLAS worker), so threads
    started later inherit it. Returns the names of the others set; raises :class:`RealtimeError`
    when the calling thread is refused."""
    set_fifo(priority)
    done = []
    for tid, name in thread_names().items():
        try:
            if os.sched_getscheduler(tid) == os.SCHED_FIFO:
                continue
            set_fifo(priority, tid)
            done.append(name)
        except OSError:  # RealtimeError included: the thread exited meanwhile
            continue
    return done


def thread_names() -> dict[int, str]:
    """``{tid: name}`` of this process's threads (empty where /proc is unavailable)."""
    out: dict[int, str] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for t in tids:
        try:
            with open(f"/proc/self/task/{t}/comm") as f:
                out[int(t)] = f.read().strip()
        except (OSError, ValueError):
            continue  # the thread exited meanwhile
    return out


def boost_zenoh_threads(priority: int, done: set[int]) -> list[str]:
    """SCHED_FIFO ``priority`` for every Zenoh thread not in ``done`` (tids, updated in place).

    Returns the names of the threads boosted now. Raises :class:`RealtimeError` when refused.
    """
    boosted = []
    for tid, name in thread_names().items():
        if tid in done or not name.startswith(ZENOH_THREAD_PREFIXES):
            continue
        try:
            set_fifo(priority, tid)
        except RealtimeError:
            if tid not in thread_names():
                continue  # exited between listing and setting
            raise
        done.add(tid)
        boosted.append(name)
    return boosted


def fifo_priority(tid: int = 0) -> int:
    """The SCHED_FIFO priority of thread ``tid`` (0: calling), or 0 under another policy."""
    if os.sched_getscheduler(tid) != os.SCHED_FIFO:
        return 0
    return os.sched_getparam(tid).sched_priority


def name_os_threads(process_name: str | None = None) -> list[str]:
    """Give every Python thread of this process that still carries the process's name in the
    kernel (``/proc/self/task/N/comm``, what ``top -H``, ``ps -L`` and ``/proc`` readers show)
    its Python name, cut to the kernel's 15 characters; returns the names set. Threads started
    by native libraries keep theirs. Where /proc is unavailable nothing happens."""
    import threading

    names = thread_names()
    base = process_name if process_name is not None else names.get(os.getpid(), "")
    done = []
    for t in threading.enumerate():
        tid = t.native_id
        if tid is None or tid == os.getpid() or names.get(tid) != base:
            continue
        name = t.name[:15]
        try:
            with open(f"/proc/self/task/{tid}/comm", "w") as f:
                f.write(name)
        except OSError:  # exited meanwhile, or no /proc
            continue
        done.append(name)
    return done
