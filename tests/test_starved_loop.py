"""A starved control loop: a CPU hog at higher priority, and the flight log on a full disk.

Pure parts first (the gate's late-beat rule, the recorder's counters on a full disk), then full
stack (simulator + one ``flightd run``, docs/fault-tests.md):

- a SCHED_FIFO busy loop above the daemon's priority, pinned for a bounded time to the one CPU
  the daemon is pinned to, starves its control and safety threads alike: the loop watchdog
  (``safety.loop_budget_s``) fails safe, and the reason is in the flight log;
- the daemon's ``log.dir`` on a small tmpfs (in a private mount namespace of its own) that fills
  in flight: records are dropped and counted (the state's ``drops``, the timing summary), the
  control loop keeps its period within the watchdog budget and nothing fails safe.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading

import pytest
import yaml

from flightd.config import load_vehicle_config
from flightd.io.flightlog import FlightLog, read_messages
from flightd.vehicle.gate import Gate
from flightd.vehicle.outputs import FlightRecorder
from sim.scenario.stack import Stack, spawn_logged, stop_proc
from tests.helpers import wait_until

LOOP_BUDGET_S = 0.1
#: the daemon's control.realtime_priority (its other threads: 10 below) and the hog's, above it
DAEMON_PRIORITY = 20
HOG_PRIORITY = 60
HOG_S = 0.3


def _cfg(tmp_path, extra: dict | None = None):
    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
        "safety": {"loop_budget_s": LOOP_BUDGET_S},
        "log": {"dir": str(tmp_path / "logs")},
    }
    for k, v in (extra or {}).items():
        data.setdefault(k, {}).update(v)
    p = tmp_path / "v.yaml"
    p.write_text(yaml.safe_dump(data))
    return load_vehicle_config(str(p))


# ---------------------------------------------------------------------------------------------
# pure parts


def test_a_late_tick_while_commanding_trips_the_failsafe(tmp_path):
    """The safety thread can be starved together with the control thread: the first tick after
    the stall must not pass for health."""
    trips: list[str] = []
    g = Gate(
        _cfg(tmp_path),
        link=None,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=trips.append,
        log_event=lambda rec: None,
    )
    g.heartbeat(10.0)
    g.heartbeat(10.5)  # not commanding: a slow loop on the ground is no failsafe
    assert not g.tripped
    assert g.start()
    g.heartbeat(10.51)
    g.heartbeat(10.51 + LOOP_BUDGET_S * 0.9)
    assert not g.tripped
    g.heartbeat(11.0)
    assert g.tripped and not g.commanding
    assert len(trips) == 1 and trips[0].startswith("control loop stalled: no tick for 0.4")


def test_recorder_on_a_full_disk_counts_what_it_drops(tmp_path):
    """Every file's drops add up; the state message gets them as ``drops["flight_log"]``."""
    cfg = _cfg(tmp_path)

    def full_disk(path):
        return FlightLog(path, opener=lambda _p: open("/dev/full", "wb"), flush_period_s=0.05)

    rec = FlightRecorder(cfg, full_disk)
    assert rec.drops() == {}
    rec.open()
    wait_until(lambda: rec._log.write_error is not None, 10.0, 0.01, "the writer sees the full disk")
    for i in range(30):
        rec.log("/events", {"i": i})
    rec.close({"ticks": 0})  # the final /timing record is one more drop
    assert rec.counters() == {
        "flight_log_written": 0,
        "flight_log_dropped": 31,
        "flight_log_encode_errors": 0,
    }
    assert rec.drops() == {"flight_log": 31}


# ---------------------------------------------------------------------------------------------
# full stack


def _realtime_unavailable() -> str:
    try:
        res = subprocess.run(["chrt", "-f", "1", "true"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"chrt not usable: {exc}"
    if res.returncode != 0:
        return f"SCHED_FIFO not permitted here: {res.stderr.strip()}"
    if len(os.sched_getaffinity(0)) < 2:
        return "needs two CPUs (one for the starved daemon, one for the simulator)"
    return ""


def _pin(pid: int, cpus: set[int]) -> None:
    """Every thread of process ``pid`` (threads started later inherit it) onto ``cpus``."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(ProcessLookupError):
            os.sched_setaffinity(int(tid), cpus)


def _fly(s: Stack) -> None:
    s.wait_mission(1, "ready", 120)
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "sim: on the ground")
    s.command("start", 1)
    s.wait_mission(1, "track", 90)
    s.wait(lambda: s.sim_vehicle(1)["mode"] == "OFFBOARD", 10, "sim in OFFBOARD")


def _events(log_dir: str) -> list[dict]:
    out = []
    for name in sorted(os.listdir(log_dir)):
        out += [m for t, _, m in read_messages(os.path.join(log_dir, name)) if t == "/events"]
    return out


def _exit_timing(text: str) -> dict:
    m = re.search(r"vehicle 1 timing: (\{.*\})", text)
    assert m, "no timing line at exit"
    return json.loads(m.group(1))


HOG = """
import os, sys, time
cpu, prio, spin_s = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
t_end = time.monotonic() + spin_s
while time.monotonic() < t_end:
    pass
print("spun", spin_s, flush=True)
"""


@pytest.mark.fullstack
def test_cpu_hog_above_the_daemon_trips_the_loop_watchdog(tmp_path):
    why = _realtime_unavailable()
    if why:
        pytest.skip(why)
    cpus = sorted(os.sched_getaffinity(0))
    daemon_cpu, sim_cpus = cpus[-1], set(cpus[:-1])
    s = Stack(
        str(tmp_path),
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        vehicle_cfg={
            "control": {"realtime_priority": DAEMON_PRIORITY},
            # own mocap also stops for the hog's duration: its timeout must not be what trips
            "safety": {"loop_budget_s": LOOP_BUDGET_S, "mocap_timeout_s": 0.5, "failsafe": "land"},
        },
    )
    hog = None
    try:
        s.start()
        _pin(s.sim.popen.pid, sim_cpus)
        _fly(s)
        d = s.daemons[1]
        _pin(d.popen.pid, {daemon_cpu})
        s.wait(lambda: s.state(1).mission_state == "track" and s.state_age_s(1) < 0.2, 10, "flying pinned")
        hog = subprocess.Popen(
            [sys.executable, "-c", HOG, str(daemon_cpu), str(HOG_PRIORITY), str(HOG_S)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert hog.wait(30) == 0 and "spun" in hog.stdout.read()
        st = s.wait_mission(1, "failsafe", 5)
        assert "control loop stalled" in st.last_error, st.last_error
        s.wait(lambda: s.sim_vehicle(1)["mode"] == "LAND", 5, "autopilot commanded to land")
        s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")
        assert s.stop_daemon(1, timeout_s=20) == 0
        reasons = [
            e["reason"] for e in _events(os.path.join(str(tmp_path), "uav1")) if e["event"] == "failsafe"
        ]
        assert reasons and reasons[0].startswith("control loop stalled: no tick for"), reasons
        gap_s = float(re.search(r"no tick for ([0-9.]+) s", reasons[0]).group(1))
        assert gap_s > LOOP_BUDGET_S
    finally:
        if hog is not None and hog.poll() is None:
            hog.kill()
            hog.wait(5)
        s.close()


@pytest.mark.fullstack
def test_full_log_disk_drops_records_never_a_tick(tmp_path):
    res = subprocess.run(["unshare", "--mount", "true"], capture_output=True, text=True, timeout=10)
    if res.returncode != 0:
        pytest.skip(f"needs a private mount namespace for the tmpfs (root): {res.stderr.strip()}")
    why = _realtime_unavailable()
    out = str(tmp_path)
    log_dir = os.path.join(out, "full-disk")
    os.makedirs(log_dir)
    s = Stack(
        out,
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        vehicle_cfg={
            "control": {"realtime_priority": 0 if why else DAEMON_PRIORITY},
            "safety": {"loop_budget_s": LOOP_BUDGET_S, "failsafe": "land"},
            "log": {"dir": log_dir},
        },
    )
    try:
        s.start(daemons=False)
        # The daemon in a mount namespace of its own, its log dir a 64 KiB tmpfs there: the disk
        # fills in flight, and the mount goes away with the process.
        mount = 'mount -t tmpfs -o size=64k,mode=0755 flightd-full "$0" && exec "$@"'
        argv = ["unshare", "--mount", "--propagation", "private", "sh", "-c", mount, log_dir]
        argv += [sys.executable, "-m", "flightd.cli", "run", "--config", s.vehicle_yamls[0]]
        s.daemons[1] = spawn_logged("daemon1", argv, out)
        _fly(s)
        st = s.wait(
            lambda: (st := s.state(1)) and st.drops.get("flight_log", 0) > 100 and st,
            60,
            "log records dropped",
        )
        assert st.mission_state == "track" and "failsafe" not in st.last_error, st.last_error
        s.command("land", 1)
        s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")
        s.wait_mission(1, ("landed", "preflight", "ready"), 20)
        assert s.stop_daemon(1, timeout_s=20) == 0
        text = s.daemons[1].text()
        assert "No space left on device" in text and "FAILSAFE" not in text
        timing = _exit_timing(text)
        assert timing["flight_log_dropped"] > 100 and timing["flight_log_written"] > 0, timing
        # no tick stalled: the longest period stays inside the watchdog's budget
        longest_ms = 1e3 / load_vehicle_config(s.vehicle_yamls[0]).control.rate_hz + timing["jitter_max_ms"]
        assert longest_ms < 1e3 * LOOP_BUDGET_S, timing
        assert not os.listdir(log_dir)  # the tmpfs was the daemon's alone
    finally:
        d = s.daemons.get(1)
        if d is not None and d.alive():
            stop_proc(d, 20.0, signal.SIGTERM)
        s.close()
