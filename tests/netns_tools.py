"""Network namespaces for the fleet-across-hosts test, and the two small programs it runs in them.

Threads: :class:`Topology` runs on the test's thread (it calls ``ip``); ``relay`` and ``watch``
are the main threads of their own processes (``python tests/netns_tools.py relay|watch ...``,
started with ``ip netns exec``).

The topology (docs/fleet-network.md): a ``ground`` namespace holds a bridge (the fleet's
switch, 198.18.0.1/24), the Zenoh router, the simulator (mocap host and autopilots) and these
helpers; each vehicle namespace holds one daemon, on the bridge through a veth pair (its
Wi-Fi, 198.18.0.(10+i)/24), and has a second veth pair straight to the ground namespace that
carries only MAVLink (198.19.i.2/24 to 198.19.i.1/24): it stands for the autopilot's serial
link inside the airframe, so cutting the fleet link does not cut the autopilot. Every address is
in the benchmarking range 198.18.0.0/15; no namespace has a default route, and nothing is ever
created in, or bridged to, the namespace the test runs in.

- ``relay``: the simulator talks MAVLink on its own loopback; the relay (in the ground
  namespace) forwards each vehicle's datagrams between the simulator's loopback port and the
  daemon's address on the MAVLink veth, both ways, byte for byte.
- ``watch``: a Zenoh client of the router that prints each vehicle's state (and the simulator's
  per-vehicle status) as one JSON line, at most ``--rate-hz`` per vehicle.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import time

#: the benchmarking range (RFC 2544); every address the topology hands out lies inside it
BENCH_NET = ipaddress.ip_network("198.18.0.0/15")


def run_ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """``ip ARGS`` (raises CalledProcessError naming stderr when ``check`` and it fails)."""
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and res.returncode != 0:
        raise subprocess.CalledProcessError(res.returncode, ["ip", *args], res.stdout, res.stderr)
    return res


def netns_unavailable() -> str:
    """Why this process cannot make network namespaces ('' when it can): tries one and deletes it."""
    name = f"fdprobe{os.getpid()}"
    try:
        res = run_ip("netns", "add", name, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`ip` not usable: {exc}"
    if res.returncode != 0:
        return f"`ip netns add` not permitted here: {res.stderr.strip()}"
    run_ip("netns", "del", name, check=False)
    return ""


class Topology:
    """The namespaces and links of one test run; names carry ``tag`` (the test's pid), and
    :meth:`delete` removes all of them (also what a half-made :meth:`create` left)."""

    def __init__(self, tag: str, n_vehicles: int):
        self.tag = tag
        self.n = n_vehicles
        self.ground = f"fdg{tag}"
        self.vehicle_ns = {i: f"fdv{tag}v{i}" for i in range(1, n_vehicles + 1)}
        self.bridge = f"fb{tag}"
        #: ground-side end of vehicle i's fleet veth (a bridge port: the one the test cuts)
        self.fleet_port = {i: f"fg{tag}v{i}" for i in self.vehicle_ns}
        self._vehicle_fleet_if = {i: f"fv{tag}v{i}" for i in self.vehicle_ns}
        self._ground_serial_if = {i: f"sg{tag}v{i}" for i in self.vehicle_ns}
        self._vehicle_serial_if = {i: f"sv{tag}v{i}" for i in self.vehicle_ns}
        self.router_addr = "198.18.0.1"
        self.fleet_addr = {i: f"198.18.0.{10 + i}" for i in self.vehicle_ns}
        self.serial_ground_addr = {i: f"198.19.{i}.1" for i in self.vehicle_ns}
        self.serial_vehicle_addr = {i: f"198.19.{i}.2" for i in self.vehicle_ns}
        for a in [self.router_addr, *self.fleet_addr.values(), *self.serial_ground_addr.values()]:
            assert ipaddress.ip_address(a) in BENCH_NET, a
        for a in self.serial_vehicle_addr.values():
            assert ipaddress.ip_address(a) in BENCH_NET, a

    @property
    def namespaces(self) -> list[str]:
        return [self.ground, *self.vehicle_ns.values()]

    def create(self) -> None:
        g = self.ground
        for ns in self.namespaces:
            run_ip("netns", "add", ns)
            run_ip("-n", ns, "link", "set", "lo", "up")
        run_ip("-n", g, "link", "add", self.bridge, "type", "bridge")
        run_ip("-n", g, "addr", "add", f"{self.router_addr}/24", "dev", self.bridge)
        run_ip("-n", g, "link", "set", self.bridge, "up")
        for i, ns in self.vehicle_ns.items():
            # Both ends are made directly in their namespaces: nothing appears in ours.
            fg, fv = self.fleet_port[i], self._vehicle_fleet_if[i]
            run_ip("link", "add", fg, "netns", g, "type", "veth", "peer", "name", fv, "netns", ns)
            run_ip("-n", g, "link", "set", fg, "master", self.bridge)
            run_ip("-n", g, "link", "set", fg, "up")
            run_ip("-n", ns, "addr", "add", f"{self.fleet_addr[i]}/24", "dev", fv)
            run_ip("-n", ns, "link", "set", fv, "up")
            sg, sv = self._ground_serial_if[i], self._vehicle_serial_if[i]
            run_ip("link", "add", sg, "netns", g, "type", "veth", "peer", "name", sv, "netns", ns)
            run_ip("-n", g, "addr", "add", f"{self.serial_ground_addr[i]}/24", "dev", sg)
            run_ip("-n", g, "link", "set", sg, "up")
            run_ip("-n", ns, "addr", "add", f"{self.serial_vehicle_addr[i]}/24", "dev", sv)
            run_ip("-n", ns, "link", "set", sv, "up")

    def delete(self) -> list[str]:
        """Delete every namespace of this run (their links go with them); returns the errors."""
        errors = []
        for ns in self.namespaces:
            res = run_ip("netns", "del", ns, check=False)
            if res.returncode != 0 and "No such file" not in res.stderr:
                errors.append(f"{ns}: {res.stderr.strip()}")
        return errors

    def default_routes(self) -> dict[str, str]:
        """Each namespace's default routes (IPv4 and IPv6), '' where there is none."""
        out = {}
        for ns in self.namespaces:
            r4 = run_ip("-n", ns, "-4", "route", "show", "default").stdout.strip()
            r6 = run_ip("-n", ns, "-6", "route", "show", "default").stdout.strip()
            out[ns] = (r4 + " " + r6).strip()
        return out

    def addresses(self) -> list[str]:
        """Every global IPv4 address of every namespace (loopback left out)."""
        found = []
        for ns in self.namespaces:
            res = run_ip("-n", ns, "-j", "-4", "addr", "show")
            for link in json.loads(res.stdout or "[]"):
                for a in link.get("addr_info", []):
                    if a.get("scope") == "global":
                        found.append(a["local"])
        return found

    def set_fleet_link(self, vehicle: int, up: bool) -> None:
        """Plug in or pull out vehicle ``vehicle``'s fleet link (at the switch: the bridge port)."""
        run_ip("-n", self.ground, "link", "set", self.fleet_port[vehicle], "up" if up else "down")

    def exec_argv(self, ns: str, argv: list[str]) -> list[str]:
        """``argv`` run inside namespace ``ns`` (``ip netns exec`` execs it: same pid)."""
        return ["ip", "netns", "exec", ns, *argv]


# ---------------------------------------------------------------------------------------------
# relay (its own process, in the ground namespace)


def relay_main(pairs: list[str]) -> int:
    """Forward UDP between ``LOCAL_PORT`` on 127.0.0.1 (where the simulator sends vehicle i's
    MAVLink) and ``DAEMON_ADDR:DAEMON_PORT`` (the daemon's MAVSDK), from ``BIND_ADDR``; each pair
    is ``LOCAL_PORT,BIND_ADDR,DAEMON_ADDR,DAEMON_PORT``. Runs until SIGTERM."""
    stop = False

    def on_term(*_):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    sel = selectors.DefaultSelector()
    for pair in pairs:
        local_port, bind_addr, daemon_addr, daemon_port = pair.split(",")
        sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sim_side.bind(("127.0.0.1", int(local_port)))
        veh_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        veh_side.bind((bind_addr, 0))
        route = {"sim_peer": None, "daemon": (daemon_addr, int(daemon_port))}
        sel.register(sim_side, selectors.EVENT_READ, ("from_sim", veh_side, route))
        sel.register(veh_side, selectors.EVENT_READ, ("from_daemon", sim_side, route))
    print("READY relay", flush=True)
    while not stop:
        for key, _ in sel.select(timeout=0.2):
            direction, other, route = key.data
            try:
                data, addr = key.fileobj.recvfrom(65535)
                if direction == "from_sim":
                    route["sim_peer"] = addr
                    other.sendto(data, route["daemon"])
                elif route["sim_peer"] is not None:
                    other.sendto(data, route["sim_peer"])
            except OSError:
                pass  # a datagram the kernel refused (no listener yet): MAVLink resends
    return 0


# ---------------------------------------------------------------------------------------------
# watch (its own process, in the ground namespace)


def watch_main(connect: str, rate_hz: float) -> int:
    """Print one JSON line per vehicle state (at most ``rate_hz`` per vehicle) and per simulator
    status, from a Zenoh client session on ``connect``. Runs until SIGTERM."""
    from flightd.io import wire
    from flightd.io.bus import Bus, zenoh_config

    stop = False

    def on_term(*_):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    bus = Bus.open(zenoh_config("client", (), (connect,), False))
    states = bus.subscribe_latest(wire.state_key_expr())
    status = bus.subscribe_latest("sim/status")
    print("READY watch", flush=True)
    last_state_s: dict[str, float] = {}
    period = 1.0 / rate_hz
    try:
        while not stop:
            got = states.take()
            while got is not None:
                key, payload, recv = got
                if recv - last_state_s.get(key, -1e9) >= period:
                    last_state_s[key] = recv
                    with contextlib.suppress(Exception):
                        st = wire.decode_state(payload)
                        print(
                            json.dumps(
                                {
                                    "kind": "state",
                                    "vid": st.vehicle_id,
                                    "mission_state": st.mission_state,
                                    "in_air": st.in_air,
                                    "armed": st.armed,
                                    "healthy": st.healthy,
                                    "last_error": st.last_error,
                                    "formation_slot": st.formation_slot,
                                    "peers_active": list(st.peers_active),
                                    "peers_avoided": list(st.peers_avoided),
                                    "position_m": [float(x) for x in st.position_m],
                                    "drops": st.drops,
                                }
                            ),
                            flush=True,
                        )
                got = states.take()
            sgot = status.take()
            if sgot is not None:
                with contextlib.suppress(Exception):
                    print(json.dumps({"kind": "sim", "status": json.loads(sgot[1])}), flush=True)
            time.sleep(0.02)
    finally:
        bus.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("relay")
    r.add_argument("pairs", nargs="+", metavar="LOCAL_PORT,BIND_ADDR,DAEMON_ADDR,DAEMON_PORT")
    w = sub.add_parser("watch")
    w.add_argument("--connect", required=True)
    w.add_argument("--rate-hz", type=float, default=10.0)
    args = p.parse_args(argv)
    if args.cmd == "relay":
        return relay_main(args.pairs)
    return watch_main(args.connect, args.rate_hz)


if __name__ == "__main__":
    sys.exit(main())
