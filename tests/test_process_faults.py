"""Leftover processes: the children of a killed ``flightd sim`` end with it, and a new process
refuses ports a leftover holds, naming it (pid and command line).

The full-stack test starts the real ``flightd sim`` on the four-drone scenario, waits until its
daemons run, SIGKILLs it, and checks that every child (the simulator and the four daemons) is
gone within a deadline. The port tests hold a port with a socket of this test process and expect
the refusal to name this process.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from flightd.io.portholders import PortInUse, check_free, holders
from sim.scenario.stack import Stack
from tests.helpers import wait_until

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (from /proc/*/stat)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid:
            out.append(int(entry))
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie awaiting its reaper counts as gone: it holds no port and no CPU)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


def _threads(pid: int) -> list[str]:
    """Each thread's name, state and kernel wait channel, to say where a leftover hangs."""
    out = []
    with contextlib.suppress(OSError):
        for tid in sorted(os.listdir(f"/proc/{pid}/task")):
            base = f"/proc/{pid}/task/{tid}"
            with contextlib.suppress(OSError), open(f"{base}/stat") as f, open(f"{base}/wchan") as w:
                st = f.read()
                name = st[st.index("(") + 1 : st.rindex(")")]
                out.append(f"{name}:{st.rsplit(')', 1)[1].split()[0]}:{w.read().strip()}")
    return out


def _my_cmdline() -> str:
    return _cmdline(os.getpid()).strip()


def test_a_held_udp_and_tcp_port_names_this_process():
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u,
        socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t,
    ):
        u.bind(("127.0.0.1", 0))
        t.bind(("127.0.0.1", 0))
        t.listen(1)
        up, tp = u.getsockname()[1], t.getsockname()[1]
        used, hs = holders("udp", up)
        assert used and [h.pid for h in hs] == [os.getpid()]
        with pytest.raises(PortInUse) as ei:
            check_free([("udp", up), ("tcp", tp)])
        text = str(ei.value)
        assert f"udp port {up} is held by pid {os.getpid()}" in text
        assert f"tcp port {tp} is held by pid {os.getpid()}" in text
        assert _my_cmdline() in text
    check_free([("udp", up), ("tcp", tp)])  # closed: free again


def test_flightd_run_refuses_a_port_a_leftover_holds(tmp_path):
    """`flightd run` on a MAVLink port this process holds: exit 1 before opening anything, and
    the message names the holder (this process: pid and command line)."""
    s = Stack(str(tmp_path), [{"flavour": "px4"}])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", s.mav_ports[0]))
        r = subprocess.run(
            [sys.executable, "-m", "flightd.cli", "run", "--config", s.vehicle_yamls[0]],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert r.returncode == 1, r.stderr
    assert "refusing to start" in r.stderr
    assert f"udp port {s.mav_ports[0]} is held by pid {os.getpid()}" in r.stderr
    assert _my_cmdline() in r.stderr


@pytest.mark.fullstack
def test_children_of_a_killed_flightd_sim_end_with_it(tmp_path):
    out = str(tmp_path / "run")
    runner = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flightd.cli",
            "sim",
            os.path.join(REPO, "configs", "four-drones.yaml"),
            "--out",
            out,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    kids: list[int] = []
    try:

        def daemons_running():
            nonlocal kids
            kids = _children(runner.pid)
            daemons = [k for k in kids if "flightd.cli run" in _cmdline(k)]
            if len(daemons) < 4:
                return False
            # each has configured itself and is up (it logs before connecting to MAVSDK)
            logs = [os.path.join(out, f"uav{i}.log") for i in range(1, 5)]
            return all(os.path.exists(p) and "connecting to" in open(p).read() for p in logs)

        wait_until(daemons_running, 90.0, 0.1, "the simulator and four daemons running")
        assert len(kids) == 5, [_cmdline(k) for k in kids]
        os.kill(runner.pid, signal.SIGKILL)
        runner.wait(10)
        try:
            wait_until(lambda: not [k for k in kids if _alive(k)], 30.0, 0.1, "every child to end")
        except AssertionError:
            left = {k: (_cmdline(k), _threads(k)) for k in kids if _alive(k)}
            raise AssertionError(f"children of the killed flightd sim still running: {left}") from None
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait(10)
        for k in kids:  # only our own children, by pid
            with contextlib.suppress(ProcessLookupError):
                if _alive(k):
                    os.kill(k, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
