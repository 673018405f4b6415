"""The templated unit systemd/flightd@.service, checked offline with systemd-analyze.

``systemd-analyze verify`` needs an instance name and a unit file it can read: the test copies the
template to ``<tmp>/flightd@3.service``. ``ExecStart`` is ``/usr/bin/env flightd ...``, so the
binary verify checks for is ``/usr/bin/env``, which exists on every system; the test also checks
a copy whose ExecStart binary does not exist is rejected, proving verify really checks.

The syscall filter is expanded the way systemd reads it (groups from ``systemd-analyze
syscall-filter``, lines in order) and checked against ``flightd.io.rtsched.SYSCALLS_USED``, which a
test derives from rtsched's own calls. Where a systemd instance runs, the daemon is also started
under the unit's sandbox with ``systemd-run`` and its control thread must reach SCHED_FIFO; that
test skips, saying so, when the manager could not give the daemon the unit's ``LimitRTPRIO=``.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from tests.helpers import SYSTEMD_UNIT, unit_main_pid, unit_run_argv

REPO = Path(__file__).resolve().parent.parent
UNIT = SYSTEMD_UNIT
RTSCHED = REPO / "flightd" / "io" / "rtsched.py"
ANALYZE = shutil.which("systemd-analyze")
#: The unit must score at or below this exposure (0 = locked down, 10 = unprotected; <= 3.9 "OK").
MAX_EXPOSURE = 2.5

pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def _instance(tmp_path: Path, text: str | None = None) -> Path:
    p = tmp_path / "flightd@3.service"
    p.write_text(UNIT.read_text() if text is None else text)
    return p


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def _settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def test_verify_passes(tmp_path):
    p = _instance(tmp_path)
    r = _run("verify", str(p), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "flightd@3.service" not in r.stderr, r.stderr  # no warnings about our unit


def test_verify_rejects_a_broken_copy(tmp_path):
    text = UNIT.read_text().replace("ExecStart=/usr/bin/env", "ExecStart=/nonexistent/flightd-binary")
    r = _run("verify", str(_instance(tmp_path, text)), cwd=tmp_path)
    assert r.returncode != 0
    assert "nonexistent" in r.stderr


def test_security_exposure_is_low(tmp_path):
    p = _instance(tmp_path)
    # --threshold is in tenths (0..100); systemd-analyze exits non-zero above it
    r = _run("security", "--offline=true", f"--threshold={round(MAX_EXPOSURE * 10)}", str(p), cwd=tmp_path)
    m = re.search(r"Overall exposure level for flightd@3\.service: (\d+\.\d+) (\w+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    score, verdict = float(m.group(1)), m.group(2)
    assert score <= MAX_EXPOSURE, f"exposure {score} {verdict} > {MAX_EXPOSURE}"
    assert verdict in ("OK", "SAFE"), verdict
    assert r.returncode == 0, r.stderr


def test_required_settings_present():
    s = _settings()
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["ExecStart"][0].startswith("/usr/bin/env flightd run --config ")
    assert s["Environment"][0] == "FLIGHTD_CONFIG=/etc/flightd/%i.yaml"
    assert s["Restart"] == ["on-failure"] and s["KillMode"] == ["mixed"]
    assert int(s["TimeoutStopSec"][0].rstrip("s")) >= 60  # long enough to land
    assert s["WatchdogSec"]
    assert s["StateDirectory"] == ["flightd/%i"] and s["LogsDirectory"] == ["flightd/%i"]
    assert s["SupplementaryGroups"] == ["dialout"] and s["DynamicUser"] == ["yes"]
    assert set(s["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert {"char-ttyACM rw", "char-ttyUSB rw", "char-ttyAMA rw"} <= set(s["DeviceAllow"])
    for key in ("ProtectSystem", "PrivateTmp", "NoNewPrivileges"):
        assert s[key] in (["strict"], ["yes"]), key
    assert "PrivateDevices" not in s and "PrivateNetwork" not in s  # would break serial / network


def test_unit_allows_the_real_time_priority_the_fleet_config_asks_for():
    import yaml

    s = _settings()
    with open(UNIT.parent.parent / "configs" / "fleet-sim.yaml") as f:
        prio = yaml.safe_load(f)["control"]["realtime_priority"]
    assert prio > 0
    assert s["RestrictRealtime"] == ["no"]
    assert int(s["LimitRTPRIO"][0]) >= prio + 1  # the control thread; Zenoh's threads run at prio + 1
    assert 0 < int(s["LimitRTTIME"][0]) <= 1_000_000  # a runaway real-time thread is stopped


def test_security_threshold_catches_an_unhardened_unit(tmp_path):
    bare = "[Service]\nType=notify\nExecStart=/usr/bin/env flightd run\n"
    r = _run(
        "security",
        "--offline=true",
        f"--threshold={round(MAX_EXPOSURE * 10)}",
        str(_instance(tmp_path, bare)),
        cwd=tmp_path,
    )
    m = re.search(r"Overall exposure level for flightd@3\.service: (\d+\.\d+)", r.stdout)
    assert m and float(m.group(1)) > MAX_EXPOSURE
    assert r.returncode != 0


# ---- the syscall filter against the real-time setup ----------------------------------------------


def _syscall_groups() -> dict[str, list[str]]:
    """Every group ``systemd-analyze syscall-filter`` knows: ``{"@name": [call or "@group", ...]}``."""
    r = subprocess.run([ANALYZE, "syscall-filter"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    groups: dict[str, list[str]] = {}
    current = None
    for raw in r.stdout.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if not raw[0].isspace():
            current = line
            groups[current] = []
        elif current is not None:
            groups[current].append(line)
    assert {"@system-service", "@resources", "@default", "@known"} <= groups.keys(), sorted(groups)
    return groups


def _expand(item: str, groups: dict[str, list[str]]) -> set[str]:
    if not item.startswith("@"):
        return {item}
    return set().union(*(_expand(m, groups) for m in groups[item]))


def _filter_allows(filter_lines: list[str], groups: dict[str, list[str]]):
    """``allowed(call) -> bool`` for ``SystemCallFilter=`` lines taken in order, as systemd does:
    the first line decides allow-list (plus @default) or deny-list; each later line adds its calls
    to that list when it has the same sense and removes them when it has the other."""
    assert filter_lines, "the unit has no SystemCallFilter="
    allow_list = not filter_lines[0].startswith("~")
    listed = _expand("@default", groups) if allow_list else set()
    for line in filter_lines:
        deny = line.startswith("~")
        calls = set().union(*(_expand(w, groups) for w in line.lstrip("~").split()))
        if deny != allow_list:  # same sense as the list
            listed |= calls
        else:
            listed -= calls
    return (lambda call: call in listed) if allow_list else (lambda call: call not in listed)


def _os_calls(path: Path) -> set[str]:
    """Names ``X`` of every ``os.X(...)`` call in a module."""
    tree = ast.parse(path.read_text())
    return {
        n.func.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Attribute)
        and isinstance(n.func.value, ast.Name)
        and n.func.value.id == "os"
    }


def _numbered_calls(tree: ast.Module) -> set[str]:
    """Names ``X`` of every ``_syscall("X", ...)`` in a module: the calls it makes by number
    through libc's ``syscall(2)``. Fails unless each names its call with a string literal and
    the module reaches libc nowhere else (no other ``ctypes`` library handle, no other use of
    the handle than its ``syscall`` function, and only inside ``_syscall``), so the set is
    complete."""
    defs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "_syscall"]
    assert len(defs) == 1, "rtsched has no single _syscall helper"
    inside = {id(n) for n in ast.walk(defs[0])}
    libraries = {"CDLL", "cdll", "PyDLL", "pydll", "LibraryLoader", "pythonapi", "LoadLibrary"}
    names = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Attribute) and n.attr in libraries:
            assert id(n) in inside, f"line {n.lineno}: a library handle outside _syscall"
        if isinstance(n, ast.Name) and n.id == "_libc" and id(n) not in inside:
            # module level: only the `_libc = None` that _syscall fills in
            assert isinstance(n.ctx, ast.Store), f"line {n.lineno}: _libc used outside _syscall"
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "_libc":
            assert n.attr == "syscall", f"line {n.lineno}: libc.{n.attr}"
        if isinstance(n, ast.Attribute) and n.attr == "syscall" and id(n) not in inside:
            raise AssertionError(f"line {n.lineno}: syscall reached outside _syscall")
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "_syscall":
            first = n.args[0] if n.args else None
            assert isinstance(first, ast.Constant) and isinstance(first.value, str), (
                f"line {n.lineno}: _syscall without a literal call name"
            )
            names.add(first.value)
    return names


def test_syscalls_used_is_what_rtsched_calls():
    """SYSCALLS_USED is derived from the code: each ``os.X(...)`` that wraps the system call X,
    and each call made by number through ``_syscall``; rtsched imports nothing else that
    reaches the kernel, and its number table has exactly the numbered calls on every
    architecture."""
    from flightd.io import rtsched

    tree = ast.parse(RTSCHED.read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom) for a in n.names}
    froms = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "os" not in froms and "ctypes" not in froms, "rtsched imports a call by name, unchecked"
    assert imported <= {"annotations", "ctypes", "os", "threading"}, imported
    known = _expand("@known", _syscall_groups())
    numbered = _numbered_calls(tree)
    assert numbered == {"sched_setattr", "sched_getattr"}
    assert numbered <= known
    for machine, table in rtsched.SYSCALL_NUMBERS.items():
        assert set(table) == numbered, machine
    calls = {c for c in _os_calls(RTSCHED) if c in known} | numbered
    assert calls == set(rtsched.SYSCALLS_USED)


def test_the_derivation_sees_a_call_made_another_way(tmp_path):
    """The checks above can fail: a libc function reached outside _syscall is caught."""
    text = RTSCHED.read_text() + "\n\ndef nice_up():\n    return ctypes.CDLL(None).setpriority(0, 0, -5)\n"
    with pytest.raises(AssertionError, match="library handle outside _syscall"):
        _numbered_calls(ast.parse(text))
    text = RTSCHED.read_text().replace('_syscall("sched_getattr"', "_syscall(NAME")
    with pytest.raises(AssertionError, match="without a literal call name"):
        _numbered_calls(ast.parse(text))


def test_unit_allows_every_call_of_the_real_time_setup_and_no_other_resource_call():
    from flightd.io import rtsched

    groups = _syscall_groups()
    allowed = _filter_allows(_settings()["SystemCallFilter"], groups)
    refused = [c for c in rtsched.SYSCALLS_USED if not allowed(c)]
    assert not refused, f"the unit refuses {refused}: the daemon would run without SCHED_FIFO"
    # nothing more than those: the rest of @resources (sched_setparam, setpriority, ...) stays refused
    resources = _expand("@resources", groups)
    assert {c for c in resources if allowed(c)} == resources & set(rtsched.SYSCALLS_USED)
    for still_refused in ("sched_setparam", "setpriority", "sched_setaffinity", "setrlimit"):
        assert not allowed(still_refused), still_refused
    assert _settings()["SystemCallErrorNumber"] == ["EPERM"]


@pytest.mark.parametrize("call", ["sched_setscheduler", "sched_setattr"])
def test_filter_expansion_sees_a_unit_that_refuses_a_call(call):
    """Without the call on the line that adds it back, ~@resources refuses it: the check above
    can fail."""
    lines = _settings()["SystemCallFilter"]
    cut = [" ".join(w for w in ln.split() if w != call) for ln in lines]
    assert cut != lines, f"no SystemCallFilter= line names {call}"
    allowed = _filter_allows([ln for ln in cut if ln], _syscall_groups())
    assert not allowed(call)
    assert allowed("sched_getscheduler") and allowed("sched_getattr") and allowed("read")


# ---- the daemon under the unit's sandbox (needs a running systemd) ------------------------------


def _no_system_manager() -> str | None:
    """Why the daemon cannot be run under systemd here (None: it can)."""
    if shutil.which("systemd-run") is None or shutil.which("systemctl") is None:
        return "systemd-run is not installed"
    r = subprocess.run(["systemctl", "is-system-running"], capture_output=True, text=True, timeout=30)
    state = r.stdout.strip()
    if state not in ("running", "degraded"):
        return f"no running systemd instance (systemctl is-system-running: {state or r.stderr.strip()})"
    if os.geteuid() != 0:
        return "starting a system unit with systemd-run needs root"
    return None


@pytest.mark.fullstack
def test_daemon_started_under_the_units_sandbox_runs_at_sched_fifo(tmp_path):
    reason = _no_system_manager()
    if reason:
        pytest.skip(reason)
    from sim.scenario.stack import Stack

    prio = 20
    unit_rtprio = int(_settings()["LimitRTPRIO"][-1])
    unit = f"flightd-sandbox-test-{os.getpid()}"
    log = tmp_path / "daemon-under-systemd.log"
    with Stack(
        str(tmp_path / "run"), [{"flavour": "px4"}], vehicle_cfg={"control": {"realtime_priority": prio}}
    ) as stack:
        stack.start(daemons=False)
        argv = unit_run_argv(unit, stack.vehicle_yamls[0], log, tmp_path)
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        try:
            pid = unit_main_pid(unit, "flightd.cli")
            assert pid > 0, f"systemd reports no main process of flightd for {unit}"
            from flightd.io import rtsched

            limit = rtsched.own_permission(pid)[0]
            if limit is not None and limit < unit_rtprio:
                # A manager without CAP_SYS_RESOURCE (in a container) cannot raise the hard
                # limit, and systemd then sets the closest value it can instead of failing.
                pytest.skip(
                    f"the service manager here gave the daemon RLIMIT_RTPRIO {limit}, not the unit's "
                    f"LimitRTPRIO={unit_rtprio}: it cannot raise the hard limit"
                )
            wanted = f"control thread SCHED_FIFO priority {prio}"
            deadline = time.monotonic() + 90.0
            text = ""
            while time.monotonic() < deadline:
                text = log.read_text() if log.exists() else ""
                if wanted in text or "thread at its inherited priority" in text:
                    break
                time.sleep(0.1)
            assert wanted in text, f"no {wanted!r} in the daemon's log:\n{text[-3000:]}"
            assert "running at normal priority" not in text, text[-3000:]
            tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
            prios = {
                os.sched_getparam(t).sched_priority for t in tids if os.sched_getscheduler(t) == os.SCHED_FIFO
            }
            assert prio in prios, prios  # the kernel's view: a thread of the unit's daemon at SCHED_FIFO prio
        finally:
            subprocess.run(["systemctl", "stop", unit], capture_output=True, timeout=90)
