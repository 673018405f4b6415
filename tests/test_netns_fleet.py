"""The fleet across hosts: each daemon in its own network namespace, joined through a Zenoh router.

Full stack, as root: the test makes the namespaces itself (tests/netns_tools.py, topology in
docs/fleet-network.md): a ground namespace with the fleet's bridge, the router (``flightd
router``), the simulator and a MAVLink relay; one namespace per vehicle with its daemon (a Zenoh
client of the router), on the bridge through its fleet veth, and a second veth that carries only
its MAVLink (the autopilot's serial link). Addresses from 198.18.0.0/15 only, no default route.

Three vehicles fly the formation; vehicle 3's fleet link is pulled at the switch
(``ip link set ... down``) and plugged back in:

- vehicle 3 loses its own mocap (it comes through the router) and fails safe by its own rule
  (``safety.mocap_timeout_s``); its autopilot, still reached over the MAVLink link, lands it;
- vehicles 1 and 2 see it lost and re-form on two slots, avoiding its last position;
- after healing, with no restart, vehicle 3's session is back: the others see it (on the
  ground: no longer avoided) and it sees them; it stays on the ground (it failed safe, and
  ``mission.autostart`` starts once per process), and the flight log holds the reason.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import yaml

from flightd.io.flightlog import read_messages
from sim.scenario.stack import spawn_logged, stop_proc
from tests.netns_tools import BENCH_NET, Topology, netns_unavailable

pytestmark = pytest.mark.fullstack

TOOLS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "netns_tools.py")
N = 3
CUT = 3
R_M = 1.5
SAFETY_M = 1.0
ROUTER_PORT = 7447  # inside the ground namespace: nothing else listens there
MAV_PORT0 = 14540
MAV_LOCAL0 = 14580
STARTS = {1: [2.0, 0.0, 0.0], 2: [-1.0, 1.7, 0.0], 3: [-1.0, -1.7, 0.0]}


class Watch:
    """The watcher process's JSON lines, parsed: the newest state per vehicle with the time
    (this process's monotonic clock) it was read, and the simulator's newest status."""

    def __init__(self, proc):
        self.proc = proc
        self._i = 0
        self._lock = threading.Lock()
        self.states: dict[int, tuple[dict, float]] = {}
        self.sim: dict[int, dict] = {}

    def poll(self) -> None:
        with self._lock:
            lines = self.proc.lines
            while self._i < len(lines):
                line = lines[self._i]
                self._i += 1
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("kind") == "state":
                    self.states[rec["vid"]] = (rec, time.monotonic())
                elif rec.get("kind") == "sim":
                    for v in rec["status"].get("vehicles", []):
                        self.sim[v["sysid"]] = v

    def state(self, vid: int, max_age_s: float = 1.0) -> dict | None:
        """Vehicle ``vid``'s newest state, if it was read within ``max_age_s``."""
        self.poll()
        got = self.states.get(vid)
        if got is None or time.monotonic() - got[1] > max_age_s:
            return None
        return got[0]

    def sim_vehicle(self, vid: int) -> dict | None:
        self.poll()
        return self.sim.get(vid)


class NetnsFleet:
    """Namespaces, processes and configs of one run; :meth:`close` always undoes all of it."""

    def __init__(self, out_dir: str):
        self.out = out_dir
        self.topo = Topology(str(os.getpid()), N)
        self.router_ep = f"tcp/{self.topo.router_addr}:{ROUTER_PORT}"
        self.procs: list = []
        self.daemons: dict = {}
        self.watch: Watch | None = None

    def spawn(self, name: str, ns: str, argv: list[str], capture: bool = False):
        p = spawn_logged(name, self.topo.exec_argv(ns, argv), self.out, capture_stdout=capture)
        self.procs.append(p)
        return p

    def wait_ready(self, proc, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(line.startswith("READY") for line in proc.lines):
                return
            if not proc.alive():
                raise RuntimeError(f"{proc.name} exited {proc.popen.returncode}: {proc.text()[-2000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"{proc.name} did not print READY in time: {proc.text()[-2000:]}")

    def write_configs(self) -> None:
        t = self.topo
        sim = {
            "vehicles": [
                {
                    "flavour": "px4",
                    "sysid": i,
                    "start_enu_m": STARTS[i],
                    "mavlink_port": MAV_PORT0 + i,
                    "mavlink_local_port": MAV_LOCAL0 + i,
                }
                for i in t.vehicle_ns
            ],
            "zenoh": {"mode": "client", "listen": [], "connect": [self.router_ep], "multicast": False},
            "target": {"kind": "static", "position_m": [0.0, 0.0, 0.0]},
            "status": {"rate_hz": 10.0, "print_period_s": 5.0},
        }
        self.sim_yaml = os.path.join(self.out, "sim.yaml")
        with open(self.sim_yaml, "w") as f:
            yaml.safe_dump(sim, f, sort_keys=False)
        self.vehicle_yamls = {}
        for i in t.vehicle_ns:
            v = {
                "vehicle": {
                    "id": i,
                    # the daemon's end of its MAVLink link, inside its own namespace
                    "mavlink_url": f"udpin://{t.serial_vehicle_addr[i]}:{MAV_PORT0 + i}",
                    "hover_thrust_norm": 0.49,
                    "connect_timeout_s": 30.0,
                },
                "zenoh": {"mode": "client", "listen": [], "connect": [self.router_ep]},
                "peers": [p for p in t.vehicle_ns if p != i],
                "formation": {"slots": N, "slot": i - 1, "target_distance_m": R_M, "altitude_m": 1.5},
                "planner": {"safety_distance_m": SAFETY_M},
                "mission": {"autostart": True},
                # a lost peer stays avoided until it is seen on the ground (not forgotten first)
                "safety": {"failsafe": "land", "peer_forget_s": 300.0},
                "log": {"dir": os.path.join(self.out, f"uav{i}")},
            }
            path = os.path.join(self.out, f"uav{i}.yaml")
            with open(path, "w") as f:
                yaml.safe_dump(v, f, sort_keys=False)
            self.vehicle_yamls[i] = path

    def start(self) -> None:
        t = self.topo
        t.create()
        self.write_configs()
        py = sys.executable
        router = self.spawn(
            "router", t.ground, [py, "-m", "flightd.cli", "router", "--listen", self.router_ep], capture=True
        )
        self.wait_ready(router)
        pairs = [
            f"{MAV_PORT0 + i},{t.serial_ground_addr[i]},{t.serial_vehicle_addr[i]},{MAV_PORT0 + i}"
            for i in t.vehicle_ns
        ]
        self.wait_ready(self.spawn("relay", t.ground, [py, TOOLS, "relay", *pairs], capture=True))
        self.wait_ready(
            self.spawn("sim", t.ground, [py, "-m", "sim.cli", "--config", self.sim_yaml], capture=True)
        )
        watch = self.spawn("watch", t.ground, [py, TOOLS, "watch", "--connect", self.router_ep], capture=True)
        self.wait_ready(watch)
        self.watch = Watch(watch)
        for i, ns in t.vehicle_ns.items():
            self.daemons[i] = self.spawn(
                f"daemon{i}", ns, [py, "-m", "flightd.cli", "run", "--config", self.vehicle_yamls[i]]
            )

    def wait(self, pred, timeout_s: float, what: str, step_s: float = 0.05):
        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            try:
                last = pred()
            except Exception as exc:  # a state not there yet
                last = exc
            if last and not isinstance(last, Exception):
                return last
            for vid, d in self.daemons.items():
                if not d.alive() and not getattr(d, "_expected_exit", False):
                    tail = d.text()[-3000:]
                    raise AssertionError(f"daemon {vid} exited {d.popen.returncode} ({what}):\n{tail}")
            time.sleep(step_s)
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last {last!r})")

    def ctl(self, command: str):
        argv = [sys.executable, "-m", "flightd.cli", "ctl", command, "--all", "--mode", "client"]
        argv += ["--connect", self.router_ep, "--timeout", "10"]
        return subprocess.run(
            self.topo.exec_argv(self.topo.ground, argv), capture_output=True, text=True, timeout=60
        )

    def stop_daemon(self, vid: int, timeout_s: float) -> int | None:
        d = self.daemons[vid]
        d._expected_exit = True
        return stop_proc(d, timeout_s)

    def close(self) -> list[str]:
        errors = []
        for vid in list(self.daemons):
            with contextlib.suppress(Exception):
                self.stop_daemon(vid, 30.0)
        for p in reversed(self.procs):
            with contextlib.suppress(Exception):
                stop_proc(p, 10.0, signal.SIGTERM)
        errors += self.topo.delete()
        return errors


@pytest.fixture
def fleet(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(f"needs root with network namespaces: {why}")
    f = NetnsFleet(str(tmp_path))
    try:
        f.start()
        yield f
    finally:
        errors = f.close()
        assert not errors, f"namespaces left behind: {errors}"


def test_fleet_across_namespaces_cut_and_heal(fleet):
    f, t = fleet, fleet.topo
    w = f.watch
    # No way out: no default route anywhere, every address in the benchmarking range.
    assert all(r == "" for r in t.default_routes().values()), t.default_routes()
    addrs = t.addresses()
    assert addrs and all(ipaddress.ip_address(a) in BENCH_NET for a in addrs), addrs

    everyone = set(t.vehicle_ns)

    def flying_together(vid):
        s = w.state(vid)
        return s and s["mission_state"] == "track" and set(s["peers_active"]) == everyone - {vid} and s

    for vid in everyone:
        f.wait(lambda vid=vid: flying_together(vid), 150, f"vehicle {vid} in track with both peers")
    assert {w.state(v)["formation_slot"] for v in everyone} == {0, 1, 2}
    pid_cut = f.daemons[CUT].popen.pid

    # -- pull vehicle 3's fleet link at the switch ------------------------------------------
    t.set_fleet_link(CUT, up=False)
    survivors = everyone - {CUT}
    # its autopilot (over the MAVLink link, which is not cut) is told to land: the daemon failed
    # safe. Its failsafe stops offboard first (PX4 holds for that instant) and then lands.
    f.wait(
        lambda: (v := w.sim_vehicle(CUT)) and v["mode"] == "LAND",
        5,
        "vehicle 3's autopilot commanded to land",
    )
    assert "FAILSAFE (land)" in f.daemons[CUT].text(), f.daemons[CUT].text()[-3000:]

    def reformed(vid):
        s = w.state(vid)
        return (
            s
            and s["mission_state"] == "track"
            and s["peers_active"] == sorted(survivors - {vid})
            and CUT in s["peers_avoided"]
            and s
        )

    for vid in survivors:
        f.wait(lambda vid=vid: reformed(vid), 15, f"vehicle {vid} re-formed without vehicle 3")
    f.wait(
        lambda: {w.state(v)["formation_slot"] for v in survivors} == {0, 1},
        10,
        "two slots among the survivors",
    )
    # nothing of vehicle 3 crosses the cut link
    assert w.state(CUT, max_age_s=0.5) is None
    f.wait(
        lambda: (v := w.sim_vehicle(CUT)) and not v["armed"] and v["landed"],
        60,
        "vehicle 3 landed and disarmed",
    )

    # -- plug it back in --------------------------------------------------------------------
    t.set_fleet_link(CUT, up=True)
    back = f.wait(lambda: w.state(CUT, max_age_s=0.3), 30, "vehicle 3's state through the router again")
    assert f.daemons[CUT].alive() and f.daemons[CUT].popen.pid == pid_cut  # no restart
    assert not back["in_air"] and back["mission_state"] not in ("takeoff", "track", "hold", "land"), back
    # it hears the others again, and they see it: on the ground, so no longer an obstacle
    f.wait(
        lambda: (s := w.state(CUT)) and s["peers_active"] == sorted(survivors),
        15,
        "vehicle 3 sees both peers",
    )
    for vid in survivors:
        f.wait(
            lambda vid=vid: (
                (s := w.state(vid)) and s["peers_avoided"] == [] and s["mission_state"] == "track"
            ),
            15,
            f"vehicle {vid} sees vehicle 3 on the ground",
        )
        # still two slots: vehicle 3 failed safe and stays down until told to start
        assert w.state(vid)["peers_active"] == sorted(survivors - {vid})
    # on the ground, wherever its pre-flight checks are after the mocap came back: never started
    ground = ("landed", "preflight", "wait_mocap", "forward_mocap", "ready", "failsafe")
    assert w.state(CUT)["mission_state"] in ground, w.state(CUT)
    assert not w.sim_vehicle(CUT)["armed"]

    # -- land the rest, stop everyone -------------------------------------------------------
    res = f.ctl("land")
    assert res.returncode == 0, res.stderr
    for vid in survivors:
        f.wait(
            lambda vid=vid: (v := w.sim_vehicle(vid)) and not v["armed"] and v["landed"],
            60,
            f"vehicle {vid} landed and disarmed",
        )
    for vid in everyone:
        assert f.stop_daemon(vid, 30.0) == 0, f.daemons[vid].text()[-3000:]

    # vehicle 3's flight log says why it failed safe
    logs = sorted(os.listdir(os.path.join(f.out, f"uav{CUT}")))
    reasons = [
        m.get("reason", "")
        for name in logs
        for topic, _t, m in read_messages(os.path.join(f.out, f"uav{CUT}", name))
        if topic == "/events" and m.get("event") == "failsafe"
    ]
    assert any("mocap of self stale" in r for r in reasons), reasons
