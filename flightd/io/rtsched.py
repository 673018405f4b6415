"""SCHED_FIFO priority, or a short EEVDF time slice, for the threads on the control path. Linux only.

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
blocking, so a runaway thread gets SIGXCPU instead of freezing the machine. A refusal names
its likely cause (:func:`refusal_reason`): when the process holds neither, that; when it holds
one, the kernel refused for another reason, a system-call filter (systemd's
``SystemCallFilter=``, ``RestrictRealtime=yes``) or a cgroup with no real-time budget.

At normal priority (SCHED_OTHER) Linux 6.12 and later let a thread ask for its own time slice
(:func:`set_slice`: ``sched_setattr`` with ``sched_runtime`` = the slice in ns, which the kernel
clamps to 0.1..100 ms; no privilege is needed). EEVDF gives a thread with a shorter slice an
earlier virtual deadline, so a short-slice thread that wakes is picked sooner and, with the
scheduler feature PREEMPT_SHORT (on by default), may preempt a longer-slice thread running on
its CPU. Older kernels accept the call and ignore the field: :func:`set_slice` reads the slice
back with ``sched_getattr`` and raises :class:`RealtimeError` when it did not take.
:func:`slice_process` puts every thread of a process on one slice (new threads inherit their
creator's), for the same GIL reason as :func:`fifo_process`. glibc wraps neither call, so they
go through ``syscall(2)`` with the numbers of :data:`SYSCALL_NUMBERS`.
"""

from __future__ import annotations

import ctypes
import os
import threading

#: The scheduling system calls this module makes: each ``os.<name>`` wraps the call of the same
#: name, and :func:`_syscall` makes the others by number. systemd/flightd@.service must allow
#: every one of them (tests/test_systemd_unit.py derives this list from the code and checks it).
SYSCALLS_USED = (
    "sched_setscheduler",
    "sched_getscheduler",
    "sched_getparam",
    "getpid",
    "uname",
    "sched_setattr",
    "sched_getattr",
)

#: ``{machine: {call: number}}`` of the calls glibc does not wrap (``os.uname().machine``).
#: x86_64: arch/x86/entry/syscalls/syscall_64.tbl; aarch64 uses the generic table,
#: include/uapi/asm-generic/unistd.h.
SYSCALL_NUMBERS: dict[str, dict[str, int]] = {
    "x86_64": {"sched_setattr": 314, "sched_getattr": 315},
    "aarch64": {"sched_setattr": 274, "sched_getattr": 275},
}
#: ``os.uname().machine`` spellings of the same architectures
_MACHINE_ALIASES = {"amd64": "x86_64", "arm64": "aarch64"}

#: ns, the range the kernel clamps a requested slice to (kernel/sched/syscalls.c)
SLICE_MIN_NS = 100_000
SLICE_MAX_NS = 100_000_000
#: ``struct sched_attr`` as the first kernel with it knew it (``SCHED_ATTR_SIZE_VER0``);
#: :func:`set_slice` passes this size so every kernel since 3.14 accepts the struct
_SCHED_ATTR_SIZE_VER0 = 48
_SCHED_FLAG_RESET_ON_FORK = 0x01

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
        rtprio, cap = own_permission()
        raise RealtimeError(
            f"SCHED_FIFO {priority} refused ({exc.strerror}): {refusal_reason(int(priority), rtprio, cap)}"
        ) from exc
    except OSError as exc:
        raise RealtimeError(f"SCHED_FIFO {priority} refused: {exc.strerror or exc}") from exc


#: bit of CAP_SYS_NICE in /proc/<pid>/status's capability masks (linux/capability.h)
CAP_SYS_NICE_BIT = 23


def own_permission(pid: int | str = "self") -> tuple[int | None, bool | None]:
    """``(RLIMIT_RTPRIO soft limit, CAP_SYS_NICE held)`` of process ``pid`` (default: this one),
    from ``/proc/<pid>/limits`` and ``/proc/<pid>/status`` (plain file reads, so no system call
    that a unit's filter might refuse); ``None`` for what cannot be read."""
    rtprio: int | None = None
    cap: bool | None = None
    try:
        with open(f"/proc/{pid}/limits") as f:
            for line in f:
                if line.startswith("Max realtime priority"):
                    rtprio = int(line.split()[3])
    except (OSError, ValueError, IndexError):
        rtprio = None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    cap = bool(int(line.split()[1], 16) >> CAP_SYS_NICE_BIT & 1)
    except (OSError, ValueError, IndexError):
        cap = None
    return rtprio, cap


def refusal_reason(priority: int, rtprio_limit: int | None, cap_sys_nice: bool | None) -> str:
    """What to change when the kernel refused SCHED_FIFO ``priority`` with EPERM, given what the
    process held (:func:`own_permission`; ``None``: unknown)."""
    if cap_sys_nice or (rtprio_limit is not None and rtprio_limit >= priority):
        held = "CAP_SYS_NICE" if cap_sys_nice else f"RLIMIT_RTPRIO {rtprio_limit}"
        return (
            f"{held} would allow it, so a system-call filter (systemd's SystemCallFilter= without "
            "sched_setscheduler, or RestrictRealtime=yes) or a cgroup without a real-time budget "
            "(cpu.rt_runtime_us 0) blocks it"
        )
    have = "unknown" if rtprio_limit is None else str(rtprio_limit)
    return f"needs CAP_SYS_NICE or LimitRTPRIO>={priority} (RLIMIT_RTPRIO here: {have})"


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


class SchedAttr(ctypes.Structure):
    """``struct sched_attr`` (include/uapi/linux/sched/types.h, ``SCHED_ATTR_SIZE_VER1``, 56
    bytes). ``sched_runtime`` is in ns: under SCHED_OTHER/SCHED_BATCH the thread's slice."""

    _fields_ = [
        ("size", ctypes.c_uint32),
        ("sched_policy", ctypes.c_uint32),
        ("sched_flags", ctypes.c_uint64),
        ("sched_nice", ctypes.c_int32),
        ("sched_priority", ctypes.c_uint32),
        ("sched_runtime", ctypes.c_uint64),
        ("sched_deadline", ctypes.c_uint64),
        ("sched_period", ctypes.c_uint64),
        ("sched_util_min", ctypes.c_uint32),
        ("sched_util_max", ctypes.c_uint32),
    ]


_libc = None


def syscall_number(name: str, machine: str | None = None) -> int:
    """The Linux number of system call ``name`` on ``machine`` (default: this one's).

    Raises :class:`RealtimeError` for an architecture or call not in :data:`SYSCALL_NUMBERS`, or
    when this kernel is not Linux."""
    if machine is None:
        uname = os.uname()
        if uname.sysname != "Linux":  # the numbers are Linux's; another kernel's mean other calls
            raise RealtimeError(f"{name} is a Linux system call, this is {uname.sysname}")
        machine = uname.machine
    m = _MACHINE_ALIASES.get(machine, machine)
    try:
        return SYSCALL_NUMBERS[m][name]
    except KeyError:
        raise RealtimeError(f"no {name} system call number known for architecture {m!r}") from None


def _syscall(name: str, *args: int | ctypes._Pointer | ctypes._CArgObject) -> None:  # type: ignore[name-defined]
    """Make system call ``name`` (a key of :data:`SYSCALL_NUMBERS`) through libc's ``syscall``;
    the integers are passed as C ``long``. Raises :class:`OSError` with the call's errno."""
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
        _libc.syscall.restype = ctypes.c_long
    nr = syscall_number(name)
    cargs = [ctypes.c_long(a) if isinstance(a, int) else a for a in args]
    if _libc.syscall(ctypes.c_long(nr), *cargs) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def get_attr(tid: int = 0) -> SchedAttr:
    """``sched_getattr`` of thread ``tid`` (0: the calling thread). Raises :class:`OSError`."""
    attr = SchedAttr()
    _syscall("sched_getattr", int(tid), ctypes.byref(attr), ctypes.sizeof(attr), 0)
    return attr


def set_slice(slice_us: int, tid: int = 0) -> int:
    """Ask for an EEVDF time slice of ``slice_us`` µs (100..100000) for thread ``tid`` (0: the
    calling thread), which must be under SCHED_OTHER or SCHED_BATCH; its nice value is kept.

    Returns the slice in ns that the kernel reports back. Raises :class:`RealtimeError` when the
    call is refused (a system-call filter, an unknown architecture) or the kernel ignored it
    (older than 6.12: the slice read back is not the one asked for), :class:`ValueError` for a
    slice out of range or a thread under another policy."""
    ns = int(slice_us) * 1000
    if not SLICE_MIN_NS <= ns <= SLICE_MAX_NS:
        raise ValueError(f"slice must be {SLICE_MIN_NS // 1000}..{SLICE_MAX_NS // 1000} us, got {slice_us}")
    try:
        cur = get_attr(tid)
    except RealtimeError:
        raise
    except OSError as exc:
        raise RealtimeError(f"sched_getattr refused ({exc.strerror}): cannot set a time slice") from exc
    if cur.sched_policy not in (os.SCHED_OTHER, os.SCHED_BATCH):
        raise ValueError(f"a time slice needs SCHED_OTHER or SCHED_BATCH, not policy {cur.sched_policy}")
    new = SchedAttr(
        size=_SCHED_ATTR_SIZE_VER0,
        sched_policy=cur.sched_policy,
        sched_flags=cur.sched_flags & _SCHED_FLAG_RESET_ON_FORK,
        sched_nice=cur.sched_nice,  # sched_setattr sets the nice value too: keep it
        sched_runtime=ns,
    )
    try:
        _syscall("sched_setattr", int(tid), ctypes.byref(new), 0)
    except RealtimeError:
        raise
    except OSError as exc:
        raise RealtimeError(f"time slice {slice_us} us refused by sched_setattr ({exc.strerror})") from exc
    got = slice_ns(tid)
    if got != ns:
        raise RealtimeError(
            f"time slice {slice_us} us ignored by the kernel (reads back {got / 1000:g} us): "
            "needs Linux >= 6.12"
        )
    return got


def slice_ns(tid: int = 0) -> int:
    """The time slice in ns the kernel reports for thread ``tid`` (0: calling) under SCHED_OTHER
    or SCHED_BATCH (the default slice unless one was asked for; 0 on kernels before 6.12)."""
    return int(get_attr(tid).sched_runtime)


def describe(tid: int = 0) -> str:
    """The scheduling of thread ``tid`` (0: calling) in words: ``"SCHED_FIFO 20"``, or the
    normal policy with the nice value when not 0 and the slice where the kernel reports one
    (Linux >= 6.12; the default slice unless one was asked for), ``"SCHED_OTHER nice -5 slice
    1400 us"``; ``"unknown"`` where the kernel does not say."""
    try:
        policy = os.sched_getscheduler(tid)
    except (OSError, AttributeError):  # AttributeError: a platform without the call
        return "unknown"
    names = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR", os.SCHED_OTHER: "SCHED_OTHER"}
    names.update({getattr(os, n): n for n in ("SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)})
    name = names.get(policy, f"policy {policy}")
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        return f"{name} {os.sched_getparam(tid).sched_priority}"
    parts = [name]
    try:
        attr = get_attr(tid)
    except (OSError, RealtimeError):
        return name
    if attr.sched_nice:
        parts.append(f"nice {attr.sched_nice}")
    if attr.sched_runtime:
        parts.append(f"slice {attr.sched_runtime // 1000} us")
    return " ".join(parts)


def slice_process(slice_us: int) -> list[str]:
    """:func:`set_slice` for the calling thread and every other thread of this process under
    SCHED_OTHER or SCHED_BATCH, so threads started later inherit the slice (a new thread takes
    its creator's). Returns the names of the others set; raises :class:`RealtimeError` or
    :class:`ValueError` as :func:`set_slice` does when the calling thread is refused."""
    set_slice(slice_us)
    done = []
    me = threading.get_native_id()
    for tid, name in thread_names().items():
        if tid == me:
            continue
        try:
            set_slice(slice_us, tid)
        except (OSError, ValueError):  # RealtimeError included: exited meanwhile, or real-time
            continue
        done.append(name)
    return done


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
