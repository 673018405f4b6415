"""The full stack as real processes: the simulator and N daemons (``flightd sim``, tests, benchmarks).

Everything runs on loopback with free ports: the simulator listens on its own Zenoh endpoint,
each daemon listens on its own and connects to the simulator and to the daemons before it, and
a watcher session (this process) connects to all of them. MAVLink: vehicle i of the simulator
sends to a free UDP port that its daemon's MAVSDK binds (``udpin://127.0.0.1:P``).

Only processes started here are signalled, by their own PID, and :meth:`Stack.close` always
stops them (SIGTERM, then SIGKILL after a timeout). A parent killed outright (SIGKILL) cannot
stop them, so every child is started with the kernel's parent-death signal (``PR_SET_PDEATHSIG``,
SIGTERM): it ends with its parent. The kernel sends it when the *thread* that forked the child
exits, not the process: spawn only from a thread that lives as long as the children (the main
thread, as ``flightd sim`` and the tests do).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import yaml

from sim import ports
from sim.config import DAEMON_REALTIME_PRIORITY, SIM_REALTIME_PRIORITY

LOOPBACK = "127.0.0.1"


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A free loopback port (:func:`sim.ports.free_port`, honouring ``FLIGHTD_PORT_RANGE``)."""
    return ports.free_port(kind)


def ep(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


def deep_update(base: dict, over: dict) -> dict:
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            deep_update(base[k], v)
        else:
            base[k] = v
    return base


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log_path: str
    lines: list[str] = field(default_factory=list)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def text(self) -> str:
        return log_text(self.log_path)


def log_text(path: str) -> str:
    """A process's log file as written so far ("" while it cannot be read)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read()
    except OSError:
        return ""


#: prctl option: the signal a child gets when the thread that forked it exits
PR_SET_PDEATHSIG = 1
#: what a child of a dead parent gets: SIGTERM, so a daemon on the ground exits at once and one
#: in the air lands first (a child that ignores it is the same leftover as before)
PARENT_DEATH_SIGNAL = signal.SIGTERM


def _die_with_parent(parent_pid: int):
    """A ``preexec_fn`` (runs in the child between fork and exec): ask for PARENT_DEATH_SIGNAL
    when the forking thread exits, and take it at once if the parent is already gone (it may
    have died between the fork and the prctl). Only async-signal-safe calls."""
    libc = ctypes.CDLL(None, use_errno=True)

    def preexec() -> None:
        if libc.prctl(PR_SET_PDEATHSIG, int(PARENT_DEATH_SIGNAL), 0, 0, 0) != 0:
            return  # not Linux-like: no parent-death signal (the parent's own stop still works)
        if os.getppid() != parent_pid:
            os.kill(os.getpid(), PARENT_DEATH_SIGNAL)

    return preexec


def spawn_logged(
    name: str, argv: list[str], out_dir: str, capture_stdout: bool = False, extra_env: dict | None = None
) -> Proc:
    """Start ``argv`` in its own session (a terminal's Ctrl-C reaches only the parent, which stops
    its children in order), stdout/stderr into ``out_dir/<name>.log``; with ``capture_stdout``
    stdout is also kept line by line in ``Proc.lines``. systemd's notify variables are not
    inherited: only the parent talks to systemd. The child gets SIGTERM when the calling
    thread exits (see the module docstring): call from the main thread."""
    log_path = os.path.join(out_dir, f"{name}.log")
    logf = open(log_path, "w", encoding="utf-8")  # closed when the process ends
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    env.update(extra_env or {})
    p = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE if capture_stdout else logf,
        stderr=logf,
        stdin=subprocess.DEVNULL,
        env=env,
        text=True,
        start_new_session=True,
        preexec_fn=_die_with_parent(os.getpid()),
    )
    proc = Proc(name, p, log_path)
    if capture_stdout:

        def pump():
            for line in p.stdout:
                proc.lines.append(line.rstrip("\n"))
                logf.write(line)
                logf.flush()

        threading.Thread(target=pump, name=f"{name}-stdout", daemon=True).start()
    return proc


def stop_proc(proc: Proc, timeout_s: float, sig: int = signal.SIGTERM) -> int | None:
    p = proc.popen
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(sig)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            p.wait(5.0)
    return p.returncode


class Stack:
    """Simulator + daemons + a watcher Zenoh session.

    ``vehicles``: list of dicts for the simulator's ``vehicles`` entries (ports are filled in).
    ``vehicle_cfg``: overrides merged into every daemon config; ``per_vehicle``: list of
    overrides per vehicle. ``sim_cfg``: overrides merged into the simulator config.
    """

    def __init__(
        self,
        out_dir: str,
        vehicles: list[dict],
        *,
        sim_cfg: dict | None = None,
        vehicle_cfg: dict | None = None,
        per_vehicle: list[dict] | None = None,
        target: dict | None = None,
    ):
        self.out_dir = out_dir
        os.makedirs(out_dir, exist_ok=True)
        n = len(vehicles)
        self.n = n
        self.sysids = [v.get("sysid", i + 1) for i, v in enumerate(vehicles)]
        self.zenoh_sim = free_port()
        self.zenoh_watch = free_port()
        self.zenoh_veh = [free_port() for _ in range(n)]
        udp = set()
        while len(udp) < 2 * n:
            udp.add(free_port(socket.SOCK_DGRAM))
        udp = sorted(udp)
        self.mav_ports, self.mav_local = udp[:n], udp[n:]
        sim = {
            "vehicles": [
                dict(
                    v,
                    sysid=self.sysids[i],
                    mavlink_port=self.mav_ports[i],
                    mavlink_local_port=self.mav_local[i],
                )
                for i, v in enumerate(vehicles)
            ],
            "zenoh": {"mode": "peer", "listen": [ep(self.zenoh_sim)], "connect": [], "multicast": False},
            "target": target or {"kind": "static", "position_m": [0.0, 0.0, 0.0]},
            "status": {"rate_hz": 10.0, "print_period_s": 5.0},
            # as in a ``flightd sim`` run: the simulated outside world keeps real time
            "realtime_priority": SIM_REALTIME_PRIORITY,
        }
        deep_update(sim, sim_cfg or {})
        self.sim_yaml = os.path.join(out_dir, "sim.yaml")
        with open(self.sim_yaml, "w") as f:
            yaml.safe_dump(sim, f, sort_keys=False)
        self.vehicle_yamls = []
        for i, sid in enumerate(self.sysids):
            peers = [s for s in self.sysids if s != sid]
            connect = [ep(self.zenoh_sim)] + [ep(p) for p in self.zenoh_veh[:i]]
            v = {
                "vehicle": {
                    "id": sid,
                    "mavlink_url": f"udpin://{LOOPBACK}:{self.mav_ports[i]}",
                    "hover_thrust_norm": 0.49,
                    "connect_timeout_s": 30.0,
                },
                "zenoh": {"mode": "peer", "listen": [ep(self.zenoh_veh[i])], "connect": connect},
                "peers": peers,
                "formation": {"slots": n, "slot": i},
                "log": {"dir": os.path.join(out_dir, f"uav{sid}")},
                # as on a vehicle, and as in a ``flightd sim`` run
                "control": {"realtime_priority": DAEMON_REALTIME_PRIORITY},
            }
            if vehicles[i].get("flavour") == "ardupilot":
                v["vehicle"]["autopilot"] = "ardupilot"
            deep_update(v, json.loads(json.dumps(vehicle_cfg or {})))
            if per_vehicle:
                deep_update(v, json.loads(json.dumps(per_vehicle[i])))
            path = os.path.join(out_dir, f"uav{sid}.yaml")
            with open(path, "w") as f:
                yaml.safe_dump(v, f, sort_keys=False)
            self.vehicle_yamls.append(path)
        self.sim: Proc | None = None
        self.daemons: dict[int, Proc] = {}
        self.bus = None
        self._states = None
        self._status = None
        self._seq = 0
        self._cmd_pubs: dict = {}

    # -- processes -----------------------------------------------------------------------------

    def start_sim(self, timeout_s: float = 30.0) -> None:
        self.sim = spawn_logged(
            "sim",
            [sys.executable, "-m", "sim.cli", "--config", self.sim_yaml],
            self.out_dir,
            capture_stdout=True,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(line.startswith("READY") for line in self.sim.lines):
                return
            if not self.sim.alive():
                raise RuntimeError(f"simulator exited {self.sim.popen.returncode}: {self.sim.text()[-2000:]}")
            time.sleep(0.05)
        raise RuntimeError("simulator did not print READY in time")

    def start_daemon(self, sysid: int, env: dict | None = None) -> Proc:
        """Start vehicle ``sysid``'s daemon; ``env``: extra environment (e.g. NOTIFY_SOCKET)."""
        i = self.sysids.index(sysid)
        proc = spawn_logged(
            f"daemon{sysid}",
            [sys.executable, "-m", "flightd.cli", "run", "--config", self.vehicle_yamls[i]],
            self.out_dir,
            extra_env=env,
        )
        self.daemons[sysid] = proc
        return proc

    def open_watch(self) -> None:
        from flightd.io import wire
        from flightd.io.bus import Bus, zenoh_config

        self.bus = Bus.open(
            zenoh_config(
                "peer",
                listen=[ep(self.zenoh_watch)],
                connect=[ep(self.zenoh_sim)] + [ep(p) for p in self.zenoh_veh],
            )
        )
        self._states = self.bus.subscribe_latest(wire.state_key_expr())
        self._status = self.bus.subscribe_latest("sim/status")

    def start(self, daemons: bool = True) -> Stack:
        self.start_sim()
        self.open_watch()
        if daemons:
            for s in self.sysids:
                self.start_daemon(s)
        return self

    # -- observation -----------------------------------------------------------------------------

    def state(self, sysid: int):
        from flightd.io import wire

        got = self._states.latest(wire.state_key(sysid))
        if got is None:
            return None
        return wire.decode_state(got[1])

    def state_age_s(self, sysid: int) -> float:
        from flightd.io import wire

        got = self._states.latest(wire.state_key(sysid))
        return float("inf") if got is None else time.monotonic() - got[2]

    def sim_status(self) -> dict | None:
        got = self._status.latest("sim/status")
        return None if got is None else json.loads(got[1])

    def sim_vehicle(self, sysid: int) -> dict | None:
        st = self.sim_status()
        if st is None:
            return None
        for v in st["vehicles"]:
            if v["sysid"] == sysid:
                return v
        return None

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
            for sid, d in self.daemons.items():
                if not d.alive() and not getattr(d, "_expected_exit", False):
                    raise AssertionError(
                        f"daemon {sid} exited {d.popen.returncode} while waiting for {what}:\n"
                        f"{d.text()[-3000:]}"
                    )
            time.sleep(step_s)
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last {last!r})")

    def wait_setpoints_quiet(self, sysid: int, quiet_s: float, within_s: float) -> int:
        """Wait until the simulator has counted no attitude setpoint for vehicle ``sysid`` for
        ``quiet_s``, a quiet spell that must begin within ``within_s``; returns the count.

        Raises AssertionError when a setpoint still arrives later than ``within_s`` from now.
        """

        def count() -> int:
            v = self.wait(lambda: self.sim_vehicle(sysid), 5.0, "simulator status")
            return v["counters"]["setpoints"]

        start = last_change = time.monotonic()
        n = count()
        while True:
            time.sleep(0.05)
            now, c = time.monotonic(), count()
            if c != n:
                n, last_change = c, now
                if last_change - start > within_s:
                    raise AssertionError(
                        f"vehicle {sysid}: setpoints still arriving {last_change - start:.1f} s on "
                        f"(allowed {within_s:g} s)"
                    )
            elif now - last_change >= quiet_s:
                return n

    def wait_mission(self, sysid: int, states, timeout_s: float):
        states = {states} if isinstance(states, str) else set(states)
        return self.wait(
            lambda: (s := self.state(sysid)) is not None and s.mission_state in states and s,
            timeout_s,
            f"vehicle {sysid} in {sorted(states)}",
        )

    # -- inputs ------------------------------------------------------------------------------------

    def command(self, command: str, sysid: int | str, timeout_s: float = 10.0) -> None:
        """Send ``command`` to vehicle ``sysid`` (or ``"all"``) once a daemon subscribes to it."""
        from flightd.io import wire

        self._seq += 1
        payload = wire.encode_command(wire.Command(command, self._seq, time.time(), "harness"))
        key = wire.command_key(sysid)
        pub = self._cmd_pubs.get(key)
        if pub is None:
            pub = self._cmd_pubs[key] = self.bus.session.declare_publisher(key)
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise AssertionError(f"no daemon subscribes to {key} within {timeout_s:g} s")
            time.sleep(0.02)
        # Matching is seen before every route is up: the same seq three times, a few ms apart
        # (the daemon drops repeats), as `flightd ctl` does.
        for _ in range(3):
            pub.put(payload)
            time.sleep(0.03)

    def ctl(self, command: str, sysid: int) -> subprocess.CompletedProcess:
        """The real ``flightd ctl`` process, connecting to the daemon's own endpoint."""
        i = self.sysids.index(sysid)
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "flightd.cli",
                "ctl",
                command,
                "--vehicle",
                str(sysid),
                "--connect",
                ep(self.zenoh_veh[i]),
                "--timeout",
                "10",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )

    def sim_command(self, sysid: int, obj: dict) -> None:
        pub = self.bus.publisher(f"sim/{sysid}/cmd", realtime=False)
        pub.put(json.dumps(obj).encode())

    def put(self, key: str, payload: bytes) -> None:
        self.bus.publisher(key, realtime=True).put(payload)

    # -- teardown --------------------------------------------------------------------------------

    def stop_daemon(self, sysid: int, timeout_s: float = 60.0, sig: int = signal.SIGTERM) -> int | None:
        d = self.daemons[sysid]
        d._expected_exit = True
        return stop_proc(d, timeout_s, sig)

    def close(self) -> None:
        for sid in list(self.daemons):
            self.stop_daemon(sid, timeout_s=30.0)
        for pub in self._cmd_pubs.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._cmd_pubs.clear()
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.sim is not None:
            stop_proc(self.sim, 10.0)

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
