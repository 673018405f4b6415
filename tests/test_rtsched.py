"""Real-time priority for the control path (Linux). These run whether or not this machine
allows SCHED_FIFO: where it does, the priority must really be set; where it does not, the
refusal must be a RealtimeError that says what is needed."""

from __future__ import annotations

import os
import threading

import pytest

from flightd.io import rtsched
from tests.helpers import free_tcp_port


def _rt_allowed() -> bool:
    """Try on a throw-away thread (policies are per thread), so this process is left alone."""
    ok = []

    def probe():
        try:
            rtsched.set_fifo(1)
            ok.append(True)
        except rtsched.RealtimeError:
            ok.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok[0]


def test_set_fifo_on_a_thread_or_a_named_refusal():
    got = {}

    def worker():
        try:
            rtsched.set_fifo(7)
            got["prio"] = rtsched.fifo_priority()
        except rtsched.RealtimeError as exc:
            got["error"] = exc.reason

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    if "error" in got:
        assert "CAP_SYS_NICE" in got["error"] or "refused" in got["error"]
    else:
        assert got["prio"] == 7
    # the calling thread (pytest's main thread) was not touched
    assert rtsched.fifo_priority() == 0


@pytest.mark.parametrize(
    ("rtprio", "cap", "says"),
    [
        (0, False, "needs CAP_SYS_NICE or LimitRTPRIO>=20 (RLIMIT_RTPRIO here: 0)"),
        (19, False, "needs CAP_SYS_NICE or LimitRTPRIO>=20 (RLIMIT_RTPRIO here: 19)"),
        (None, None, "needs CAP_SYS_NICE or LimitRTPRIO>=20 (RLIMIT_RTPRIO here: unknown)"),
        (20, False, "RLIMIT_RTPRIO 20 would allow it, so a system-call filter"),
        (0, True, "CAP_SYS_NICE would allow it, so a system-call filter"),
        (None, True, "CAP_SYS_NICE would allow it"),
    ],
)
def test_a_refusal_names_what_to_change(rtprio, cap, says):
    text = rtsched.refusal_reason(20, rtprio, cap)
    assert says in text
    assert ("SystemCallFilter=" in text) == (cap is True or (rtprio or 0) >= 20)


def test_own_permission_reads_this_process():
    import resource

    rtprio, cap = rtsched.own_permission()
    assert rtprio == resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    with open("/proc/self/status") as f:
        eff = next(int(ln.split()[1], 16) for ln in f if ln.startswith("CapEff:"))
    assert cap == bool(eff & (1 << 23))
    assert rtsched.own_permission(os.getpid()) == (rtprio, cap)  # the same process by its pid
    assert rtsched.own_permission(2**22 + 12345) == (None, None)  # no such process: unknown


def test_a_process_without_the_permission_is_told_what_it_needs():
    """A real refusal: no capabilities and RLIMIT_RTPRIO 0 (lowered first, which any process may)."""
    if os.geteuid() != 0:
        pytest.skip("dropping to another user needs root")
    got = _run_child(
        """
import json, os, resource
from flightd.io import rtsched
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
os.setgroups([]); os.setgid(65534); os.setuid(65534)  # nobody, no capabilities left
try:
    rtsched.set_fifo(5)
    print(json.dumps({"prio": rtsched.fifo_priority()}))
except rtsched.RealtimeError as exc:
    print(json.dumps({"refused": exc.reason}))
"""
    )
    assert got.get("refused", "").startswith("SCHED_FIFO 5 refused (Operation not permitted): "), got
    assert "needs CAP_SYS_NICE or LimitRTPRIO>=5 (RLIMIT_RTPRIO here: 0)" in got["refused"]


#: a seccomp filter that makes sched_setscheduler fail with EPERM and allows every other call;
#: installed by the child itself with prctl (no_new_privs first, so no privilege is needed)
_SECCOMP_CHILD = """
import ctypes, json, os
from flightd.io import rtsched
NR = {"x86_64": 144, "aarch64": 119}[os.uname().machine]  # sched_setscheduler
class Insn(ctypes.Structure):
    _fields_ = [
        ("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte), ("k", ctypes.c_uint)
    ]
class Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(Insn))]
LD_W_ABS, JEQ_K, RET_K = 0x20, 0x15, 0x06
prog = (Insn * 4)(
    Insn(LD_W_ABS, 0, 0, 0),           # seccomp_data.nr
    Insn(JEQ_K, 0, 1, NR),
    Insn(RET_K, 0, 0, 0x00050000 | 1), # SECCOMP_RET_ERRNO | EPERM
    Insn(RET_K, 0, 0, 0x7FFF0000),     # SECCOMP_RET_ALLOW
)
libc = ctypes.CDLL(None, use_errno=True)
PR_SET_NO_NEW_PRIVS, PR_SET_SECCOMP, SECCOMP_MODE_FILTER = 38, 22, 2
fprog = Prog(4, prog)
if (
    libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0
    or libc.prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, ctypes.byref(fprog), 0, 0) != 0
):
    print(json.dumps({"no_seccomp": os.strerror(ctypes.get_errno())}))
    raise SystemExit(0)
rtprio, cap = rtsched.own_permission()
try:
    rtsched.set_fifo(5)
    print(json.dumps({"prio": rtsched.fifo_priority(), "cap": cap, "rtprio": rtprio}))
except rtsched.RealtimeError as exc:
    print(json.dumps({"refused": exc.reason, "cap": cap, "rtprio": rtprio}))
"""


@pytest.mark.skipif(os.uname().machine not in ("x86_64", "aarch64"), reason="syscall number not listed here")
def test_a_refusal_by_a_syscall_filter_says_so():
    """A real kernel seccomp filter, as systemd's SystemCallFilter= installs one: the process
    holds the permission, and the refusal names the filter, not the permission."""
    if not _rt_allowed():
        pytest.skip("SCHED_FIFO is refused here without a filter, so a filter cannot be told apart")
    got = _run_child(_SECCOMP_CHILD)
    if "no_seccomp" in got:
        pytest.skip(f"this kernel takes no seccomp filter from a process: {got['no_seccomp']}")
    assert "refused" in got, f"the filter did not refuse: {got}"
    assert got["cap"] or got["rtprio"] >= 5
    assert "would allow it, so a system-call filter" in got["refused"], got
    assert "needs CAP_SYS_NICE" not in got["refused"]


@pytest.mark.parametrize("prio", [0, 100, -3])
def test_priority_out_of_range_is_refused(prio):
    with pytest.raises(ValueError, match=r"1\.\.99"):
        rtsched.set_fifo(prio)


def test_thread_names_lists_this_process():
    names = rtsched.thread_names()
    assert os.getpid() in names  # the main thread's tid is the pid
    ev = threading.Event()
    t = threading.Thread(target=ev.wait, name="probe-thread")
    t.start()
    try:
        assert t.native_id in rtsched.thread_names()
    finally:
        ev.set()
        t.join()


def _run_child(code: str) -> dict:
    """Run ``code`` in a fresh interpreter (real-time policies and Zenoh's process-wide runtime
    threads stay out of the test process) and return the JSON it prints last."""
    import json
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_boost_zenoh_threads_of_a_real_session():
    port = free_tcp_port()
    got = _run_child(
        f"""
import json, os, threading, zenoh
from flightd.io import rtsched
from tests.helpers import named_zenoh_threads, zenoh_peer_config
others = dict(rtsched.thread_names())  # before the session: none of Zenoh's
session = zenoh.open(zenoh_peer_config({port}))
names = named_zenoh_threads()
zenoh_names = sorted(n for n in names.values() if n.startswith(rtsched.ZENOH_THREAD_PREFIXES))
done = set()
try:
    boosted = rtsched.boost_zenoh_threads(5, done)
except rtsched.RealtimeError as exc:
    print(json.dumps({{"refused": exc.reason, "zenoh": zenoh_names}})); raise SystemExit(0)
out = {{
    "zenoh": zenoh_names,
    "boosted": sorted(boosted),
    "prios": sorted({{rtsched.fifo_priority(t) for t in done}}),
    "again": rtsched.boost_zenoh_threads(5, done),
    "others_fifo": sorted(n for t, n in others.items() if t in names and rtsched.fifo_priority(t)),
}}
session.close()
print(json.dumps(out))
"""
    )
    assert got["zenoh"], "a Zenoh session runs named runtime threads"
    if "refused" in got:
        assert not _rt_allowed()
        assert "SCHED_FIFO 5 refused" in got["refused"]
        return
    assert set(got["boosted"]) >= set(got["zenoh"])  # and any thread Zenoh started since
    assert got["prios"] == [5]
    # a second call does nothing twice: only a thread Zenoh started lazily since may be new
    assert not set(got["again"]) & set(got["boosted"]), got
    assert got["others_fifo"] == []  # the interpreter's own threads were not touched


def test_fifo_process_covers_earlier_and_later_threads():
    """A thread started before the call is moved too, and one started after inherits."""
    got = _run_child(
        r"""
import threading, json
from flightd.io import rtsched
ev = threading.Event()
early = threading.Thread(target=ev.wait); early.start()
try:
    rtsched.fifo_process(4)
except rtsched.RealtimeError as exc:
    ev.set(); early.join(); print(json.dumps({"refused": exc.reason})); raise SystemExit(0)
late = threading.Thread(target=ev.wait); late.start()
got = {n: rtsched.fifo_priority(t.native_id) for n, t in (("early", early), ("late", late))}
got["main"] = rtsched.fifo_priority()
ev.set(); early.join(); late.join()
print(json.dumps(got))
"""
    )
    if "refused" in got:
        assert not _rt_allowed()
        assert "SCHED_FIFO 4 refused" in got["refused"]
    else:
        assert got == {"early": 4, "late": 4, "main": 4}


# ---- the EEVDF time slice (SCHED_OTHER, Linux >= 6.12) -------------------------------------------


def _on_thread(fn):
    """``fn()`` on a throw-away thread (scheduling attributes are per thread): its result, or
    the exception it raised."""
    out = []

    def run():
        try:
            out.append(fn())
        except BaseException as exc:  # handed to the test
            out.append(exc)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return out[0]


def _slice_unsupported() -> str | None:
    """Why this kernel cannot take a custom slice (None: it can), found on a throw-away thread."""
    got = _on_thread(lambda: rtsched.set_slice(700))
    if isinstance(got, rtsched.RealtimeError):
        return got.reason
    if isinstance(got, BaseException):
        raise got
    return None


def test_syscall_number_table():
    # arch/x86/entry/syscalls/syscall_64.tbl and include/uapi/asm-generic/unistd.h
    assert rtsched.syscall_number("sched_setattr", "x86_64") == 314
    assert rtsched.syscall_number("sched_getattr", "x86_64") == 315
    assert rtsched.syscall_number("sched_setattr", "aarch64") == 274
    assert rtsched.syscall_number("sched_getattr", "aarch64") == 275
    assert rtsched.syscall_number("sched_getattr", "arm64") == 275  # the other spelling of aarch64
    with pytest.raises(rtsched.RealtimeError, match="riscv64"):
        rtsched.syscall_number("sched_setattr", "riscv64")
    with pytest.raises(rtsched.RealtimeError, match="sched_setparam"):
        rtsched.syscall_number("sched_setparam", "x86_64")


@pytest.mark.skipif(
    os.uname().machine not in rtsched.SYSCALL_NUMBERS, reason="no numbers for this architecture"
)
def test_sched_getattr_by_number_agrees_with_the_kernels_other_calls():
    """The number of this machine's sched_getattr really is that call: what it reads matches
    sched_getscheduler and getpriority for the same thread."""

    def look():
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 3)  # raising nice needs no privilege
        attr = rtsched.get_attr()
        return attr.sched_policy, attr.sched_nice, attr.size, os.sched_getscheduler(0)

    policy, nice, size, want_policy = _on_thread(look)
    assert (policy, nice) == (want_policy, 3)
    assert size >= 48  # the kernel fills in the size of its struct sched_attr


def test_a_thread_that_asks_gets_its_slice_back():
    reason = _slice_unsupported()
    if reason:
        pytest.skip(f"this kernel takes no custom slice: {reason}")

    def ask():
        before = rtsched.slice_ns()
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 2)
        got = rtsched.set_slice(350)
        return before, got, rtsched.slice_ns(), rtsched.get_attr().sched_nice, rtsched.describe()

    before, got, read_back, nice, words = _on_thread(ask)
    assert got == read_back == 350_000
    assert before != 350_000  # the default slice, which the call changed
    assert nice == 2  # sched_setattr also sets the nice value: set_slice keeps the thread's
    assert words == "SCHED_OTHER nice 2 slice 350 us"
    assert rtsched.slice_ns() != 350_000  # the calling thread (pytest's) was not touched


def test_an_unprivileged_process_may_ask_for_a_slice_but_not_set_anothers():
    """No capability is needed for the own slice; another user's thread is refused (EPERM)."""
    if os.geteuid() != 0:
        pytest.skip("dropping to another user needs root")
    reason = _slice_unsupported()
    if reason:
        pytest.skip(f"this kernel takes no custom slice: {reason}")
    got = _run_child(
        """
import json, os
from flightd.io import rtsched
os.setgroups([]); os.setgid(65534); os.setuid(65534)  # nobody, no capabilities left
out = {"own": rtsched.set_slice(400)}
try:
    rtsched.set_slice(400, 1)  # init's main thread, root's
except rtsched.RealtimeError as exc:
    out["other"] = exc.reason
print(json.dumps(out))
"""
    )
    assert got["own"] == 400_000
    assert "refused by sched_setattr (Operation not permitted)" in got["other"]


@pytest.mark.parametrize("slice_us", [0, 99, 100_001, -5])
def test_slice_out_of_range_is_refused(slice_us):
    with pytest.raises(ValueError, match=r"100\.\.100000 us"):
        rtsched.set_slice(slice_us)


def test_slice_needs_a_normal_policy():
    if not _rt_allowed():
        pytest.skip("SCHED_FIFO is refused here")

    def fifo_then_slice():
        rtsched.set_fifo(3)
        try:
            rtsched.set_slice(500)
        except ValueError as exc:
            return str(exc), rtsched.describe()
        return "accepted", rtsched.describe()

    msg, words = _on_thread(fifo_then_slice)
    assert "needs SCHED_OTHER or SCHED_BATCH" in msg
    assert words == "SCHED_FIFO 3"


_WARNING_CHILD = """
import json, logging, os
from flightd.io import rtsched
from flightd.vehicle.gate import raise_to_priority, slice_whole_process
records = []
class Keep(logging.Handler):
    def emit(self, record):
        records.append([record.levelname, record.getMessage()])
logging.getLogger("flightd.daemon").addHandler(Keep())
logging.getLogger("flightd.daemon").setLevel(logging.INFO)
PATCH
took = slice_whole_process(500, 7)
print(json.dumps({"took": took, "records": records, "control": raise_to_priority(0, 7, "control")}))
"""


@pytest.mark.skipif(os.uname().machine != "x86_64", reason="uses x86_64's sched_yield number")
def test_a_kernel_that_ignores_the_slice_gets_one_warning_and_the_daemon_runs_on():
    """A kernel before 6.12 accepts sched_setattr and drops sched_runtime under SCHED_OTHER. Stand
    in for it with a call that takes the same arguments, returns 0 and changes nothing
    (sched_yield, 24 on x86_64): the read-back catches it, and the threads keep the default."""
    patch = 'rtsched.SYSCALL_NUMBERS["x86_64"] = {**rtsched.SYSCALL_NUMBERS["x86_64"], "sched_setattr": 24}'
    got = _run_child(_WARNING_CHILD.replace("PATCH", patch))
    assert got["took"] is False
    assert [lvl for lvl, _ in got["records"]] == ["WARNING"], got
    msg = got["records"][0][1]
    assert "vehicle 7" in msg and "running with the default time slice" in msg
    assert "ignored by the kernel" in msg and "Linux >= 6.12" in msg
    assert got["control"].startswith("SCHED_OTHER") and "slice 500 us" not in got["control"]


def test_an_architecture_without_numbers_gets_a_warning_naming_it():
    machine = os.uname().machine
    got = _run_child(_WARNING_CHILD.replace("PATCH", f"rtsched.SYSCALL_NUMBERS.pop({machine!r}, None)"))
    assert got["took"] is False
    assert [lvl for lvl, _ in got["records"]] == ["WARNING"], got
    assert f"no sched_getattr system call number known for architecture {machine!r}" in got["records"][0][1]
    assert got["control"] == "SCHED_OTHER"  # describe() cannot read the slice either, but names the policy


def test_slice_whole_process_takes_and_says_so():
    reason = _slice_unsupported()
    if reason:
        pytest.skip(f"this kernel takes no custom slice: {reason}")
    got = _run_child(_WARNING_CHILD.replace("PATCH", ""))
    assert got["took"] is True
    assert got["records"] == [["INFO", "vehicle 7: time slice 500 us for the process's threads"]]
    assert got["control"] == "SCHED_OTHER slice 500 us"


def test_raise_to_priority_reports_what_the_thread_got():
    from flightd.vehicle.gate import raise_to_priority

    assert _on_thread(lambda: raise_to_priority(0, 1, "control")).startswith("SCHED_OTHER")
    if _rt_allowed():
        assert _on_thread(lambda: raise_to_priority(6, 1, "control")) == "SCHED_FIFO 6"


def test_slice_process_covers_earlier_and_later_threads_and_zenohs():
    """A thread started before the call is set too, and one started after inherits the slice:
    Zenoh's runtime threads, started by a session opened afterwards, among them."""
    reason = _slice_unsupported()
    if reason:
        pytest.skip(f"this kernel takes no custom slice: {reason}")
    port = free_tcp_port()
    got = _run_child(
        f"""
import json, threading, zenoh
from flightd.io import rtsched
from tests.helpers import named_zenoh_threads, zenoh_peer_config
ev = threading.Event()
early = threading.Thread(target=ev.wait); early.start()
others = rtsched.slice_process(450)
late = threading.Thread(target=ev.wait); late.start()
session = zenoh.open(zenoh_peer_config({port}))
names = named_zenoh_threads()
out = {{
    "others": others,
    "slices": {{n: rtsched.slice_ns(t) for t, n in names.items()}},
    "early": rtsched.slice_ns(early.native_id),
    "late": rtsched.slice_ns(late.native_id),
    "main": rtsched.slice_ns(),
}}
session.close(); ev.set(); early.join(); late.join()
print(json.dumps(out))
"""
    )
    assert got["early"] == got["late"] == got["main"] == 450_000
    assert len(got["others"]) >= 1  # at least the early thread
    zenoh_threads = {n: v for n, v in got["slices"].items() if n.startswith(rtsched.ZENOH_THREAD_PREFIXES)}
    assert zenoh_threads, got["slices"]
    assert set(zenoh_threads.values()) == {450_000}


# ---- control.slice_us in the vehicle config ------------------------------------------------------


def _vehicle_yaml(tmp_path, control: dict) -> str:
    import yaml

    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"], "connect": ["tcp/127.0.0.1:7447"]},
        "control": control,
    }
    path = tmp_path / "v.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


@pytest.mark.parametrize("value", [0, 100, 500, 100_000])
def test_slice_us_accepted(tmp_path, value):
    from flightd.config import validate

    cfg, problems = validate(_vehicle_yaml(tmp_path, {"slice_us": value}))
    assert cfg is not None, problems
    assert cfg.control.slice_us == value


def test_slice_us_defaults_to_the_kernels_slice(tmp_path):
    from flightd.config import validate

    cfg, problems = validate(_vehicle_yaml(tmp_path, {}))
    assert cfg is not None, problems
    assert cfg.control.slice_us == 0


@pytest.mark.parametrize("value", [-1, 1, 99, 100_001, 2.5, "fast", True, None])
def test_slice_us_bad_values_name_the_key(tmp_path, value):
    from flightd.config import validate

    cfg, problems = validate(_vehicle_yaml(tmp_path, {"slice_us": value}))
    assert cfg is None
    assert [k for _, k, _ in problems] == ["control.slice_us"], problems


# ---- the daemon at normal priority with a slice (full stack) -------------------------------------


@pytest.mark.fullstack
def test_daemon_at_normal_priority_runs_its_threads_on_the_asked_slice(tmp_path):
    """``control.slice_us`` with ``control.realtime_priority: 0``: the kernel reports the slice
    for every thread of the daemon (control, safety, planner, Zenoh's, MAVSDK's), and the timing
    summary at exit names what the control and safety threads got."""
    import json
    import re
    import time

    reason = _slice_unsupported()
    if reason:
        pytest.skip(f"this kernel takes no custom slice: {reason}")
    from sim.scenario.stack import Stack

    cfg = {"control": {"realtime_priority": 0, "slice_us": 450}}
    with Stack(str(tmp_path / "run"), [{"flavour": "px4"}], vehicle_cfg=cfg) as stack:
        stack.start()
        proc = stack.daemons[stack.sysids[0]]
        pid = proc.popen.pid

        def slices() -> dict[str, int]:
            out = {}
            for t in os.listdir(f"/proc/{pid}/task"):
                try:
                    with open(f"/proc/{pid}/task/{t}/comm") as f:
                        name = f.read().strip()
                    out[f"{name}/{t}"] = rtsched.slice_ns(int(t))
                except OSError:
                    continue  # the thread exited meanwhile
            return out

        deadline = time.monotonic() + 90.0
        got: dict[str, int] = {}
        while time.monotonic() < deadline:
            got = slices() if proc.alive() else {}
            names = {k.split("/")[0] for k in got}
            if {"flightd-control", "flightd-safety"} <= names and any(
                n.startswith(rtsched.ZENOH_THREAD_PREFIXES) for n in names
            ):
                break
            time.sleep(0.2)
        assert proc.alive(), proc.text()[-3000:]
        names = {k.split("/")[0] for k in got}
        assert {"flightd-control", "flightd-safety", "flightd-planner"} <= names, got
        assert any(n.startswith(rtsched.ZENOH_THREAD_PREFIXES) for n in names), got
        # every thread: the ones started before the setting, and those started since, inheriting
        assert set(got.values()) == {450_000}, got
        assert stack.stop_daemon(stack.sysids[0]) == 0
    text = proc.text()
    m = re.findall(r"vehicle 1 timing: (\{.*\})", text)
    assert m, text[-3000:]
    timing = json.loads(m[-1].replace("NaN", "null"))
    assert timing["scheduling"] == {
        "control": "SCHED_OTHER slice 450 us",
        "safety": "SCHED_OTHER slice 450 us",
    }
    assert "time slice" not in "".join(ln for ln in text.splitlines() if "WARNING" in ln)
