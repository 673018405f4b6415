"""CPU cost of the live view: ``python benchmarks/bench_live.py [--vehicles 4] [--duration-s 20]
[--reps 2] [--json FILE]``.

Runs the simulator (``python -m sim.cli``) with N PX4 vehicles hovering in HOLD after a takeoff
(as ``bench_sim.py`` does: telemetry drained on the MAVSDK ports, mocap 120 Hz on Zenoh), in
alternating runs without and with ``--live``. With ``--live``, one Foxglove WebSocket client
(:mod:`sim.live_client`) subscribes to every channel (counting, not decoding, what it gets) and
the bench publishes a daemon-like state with a reference for every vehicle at 20 Hz on
``flightd/<id>/state``, so every stream of the view is drawn. It measures the simulator
process's CPU (user + system, from /proc, all its threads: the sdk's server included) over
``--duration-s`` of wall time and prints the medians: the live view's cost is the difference,
as a fraction of one core and relative to the simulator without it.

With ``--py-spy FILE``, one more ``--live`` run (not in the medians) is sampled by py-spy over
the measuring window, every thread, without pausing the process; its collapsed stacks go to
FILE (``py-spy`` must be installed). With ``--live-only``, only ``--live`` runs are made (for
profiling).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_sim import Drain, _free_ports, cpu_s, machine
from pymavlink.dialects.v20 import common as mav

from flightd.io import wire
from flightd.io.bus import Bus, zenoh_config
from sim.cli import SimProcess


class Viewer(threading.Thread):
    """A live-view client on its own thread: subscribes to everything, counts messages/bytes."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url = url
        self.msgs = 0
        self.bytes = 0
        self.channels = 0
        self.ready = threading.Event()
        self._halt = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        from sim.live_client import LiveClient

        async def main():
            async with LiveClient(self.url) as c:
                self.channels = len(c.channels)
                await c.subscribe(list(c.channels))
                self.ready.set()
                async for _topic, _ns, payload in c.messages():
                    self.msgs += 1
                    self.bytes += len(payload)
                    if self._halt.is_set():
                        return

        try:
            asyncio.run(main())
        except BaseException as e:  # reported by the caller
            self.error = e
            self.ready.set()

    def stop(self) -> None:
        self._halt.set()
        self.join(5.0)


class StateFeed(threading.Thread):
    """Daemon-like states (with a reference) for vehicles 1..n at 20 Hz on Zenoh."""

    def __init__(self, zenoh_port: int, n: int):
        super().__init__(daemon=True)
        self.bus = Bus.open(
            zenoh_config(mode="peer", connect=[f"tcp/127.0.0.1:{zenoh_port}"], multicast=False)
        )
        self.pubs = [self.bus.publisher(wire.state_key(i + 1)) for i in range(n)]
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.05):
            for i, pub in enumerate(self.pubs):
                st = wire.VehicleState(
                    vehicle_id=i + 1,
                    stamp_s=time.time(),
                    mission_state="track",
                    position_m=[3.0 * i, 0.0, 2.5],
                    velocity_m_s=[0.0, 0.0, 0.0],
                    q=[1.0, 0.0, 0.0, 0.0],
                    reference_m=[3.0 * i, 0.3, 2.5],
                )
                pub.put(wire.encode_state(st))

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.bus.close()


def run_one(
    n: int,
    duration_s: float,
    live: bool,
    workdir: Path,
    tag: str,
    client: bool = True,
    feed_states: bool = True,
    spy_out: str | None = None,
) -> dict:
    udp = _free_ports(socket.SOCK_DGRAM, 2 * n)
    remote, local = udp[:n], udp[n:]
    zport, lport = _free_ports(socket.SOCK_STREAM, 2)
    cfg = {
        "vehicles": [
            {"start_enu_m": [3.0 * i, 0.0, 0.0], "mavlink_port": remote[i], "mavlink_local_port": local[i]}
            for i in range(n)
        ],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
        "status": {"print_period_s": 2.0},
        "target": {"kind": "waypoints", "waypoints_m": [[0, 0, 0], [4, 0, 0], [4, 3, 0]], "speed_m_s": 0.3},
    }
    extra = ["--live", "--live-port", str(lport)] if live else []
    drain = Drain(remote)
    drain.start()
    sim = SimProcess(cfg, workdir, name=f"live{tag}", extra_args=extra).start()
    viewer = feed = None
    try:
        enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(n):
            for cmd, p1, p7 in (
                (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
                (mav.MAV_CMD_NAV_TAKEOFF, 0.0, float("nan")),
            ):
                m = mav.MAVLink_command_long_message(i + 1, 1, cmd, 0, p1, 0, 0, 0, 0, 0, p7)
                tx.sendto(m.pack(enc), ("127.0.0.1", local[i]))
                time.sleep(0.05)
        tx.close()
        if live and client:
            viewer = Viewer(f"ws://127.0.0.1:{lport}")
            viewer.start()
            viewer.ready.wait(15.0)
            if viewer.error is not None:
                raise RuntimeError(f"live client failed: {viewer.error!r}")
        if live and feed_states:
            feed = StateFeed(zport, n)
            feed.start()
        time.sleep(6.0)  # climb to the takeoff altitude, then HOLD
        pid = sim.proc.pid
        spy = None
        if spy_out:
            spy = subprocess.Popen(
                [
                    *("py-spy", "record", "--pid", str(pid), "--duration", str(round(duration_s))),
                    *("--rate", "100", "--nonblocking", "--threads", "--format", "raw", "-o", spy_out),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        c0, w0 = cpu_s(pid), time.monotonic()
        m0 = viewer.msgs if viewer else 0
        b0 = viewer.bytes if viewer else 0
        time.sleep(duration_s)
        c1, w1 = cpu_s(pid), time.monotonic()
        m1 = viewer.msgs if viewer else 0
        b1 = viewer.bytes if viewer else 0
        if spy is not None:
            spy.wait(duration_s + 30.0)
    finally:
        if feed is not None:
            feed.close()
        rc = sim.stop()
        if viewer is not None:
            viewer.stop()
        drain.close()
    wall = w1 - w0
    return {
        "live": live,
        "cpu_core_fraction": (c1 - c0) / wall,
        "live_msgs_per_s": (m1 - m0) / wall,
        "live_kbytes_per_s": (b1 - b0) / wall / 1e3,
        "channels": viewer.channels if viewer else 0,
        "exit_code": rc,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--reps", type=int, default=2, help="alternating off/on pairs")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--no-client", action="store_true", help="--live runs without a WebSocket client")
    ap.add_argument("--no-states", action="store_true", help="--live runs without daemon states on Zenoh")
    ap.add_argument(
        "--py-spy", metavar="FILE", help="one more --live run sampled by py-spy (collapsed stacks)"
    )
    ap.add_argument("--live-only", action="store_true", help="no runs without --live (profiling)")
    args = ap.parse_args()
    info = machine()
    runs = []
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.reps):
            for live in (True,) if args.live_only else (False, True):
                r = run_one(
                    args.vehicles,
                    args.duration_s,
                    live,
                    Path(d),
                    f"{k}{int(live)}",
                    client=not args.no_client,
                    feed_states=not args.no_states,
                )
                runs.append(r)
                print(
                    f"  run {k} live={live!s:<5} CPU/core {r['cpu_core_fraction']:.3f} "
                    f"live msgs/s {r['live_msgs_per_s']:.0f} kB/s {r['live_kbytes_per_s']:.0f}",
                    flush=True,
                )
        if args.py_spy:
            r = run_one(
                args.vehicles,
                args.duration_s,
                True,
                Path(d),
                "spy",
                client=not args.no_client,
                feed_states=not args.no_states,
                spy_out=args.py_spy,
            )
            print(
                f"  py-spy run (not in the medians): CPU/core {r['cpu_core_fraction']:.3f}, "
                f"stacks in {args.py_spy}"
            )
    info["load_avg_after"] = os.getloadavg()
    if args.live_only:
        on = statistics.median(r["cpu_core_fraction"] for r in runs)
        print(
            f"{args.vehicles} vehicles hovering with --live: simulator {on:.3f} core (median of {len(runs)})"
        )
        return 0
    off = statistics.median(r["cpu_core_fraction"] for r in runs if not r["live"])
    on = statistics.median(r["cpu_core_fraction"] for r in runs if r["live"])
    on_runs = [r for r in runs if r["live"]]
    summary = {
        "vehicles": args.vehicles,
        "cpu_without_live": off,
        "cpu_with_live": on,
        "live_cost_core_fraction": on - off,
        "live_cost_relative": (on - off) / off if off > 0 else None,
        "live_msgs_per_s": statistics.median(r["live_msgs_per_s"] for r in on_runs),
        "live_kbytes_per_s": statistics.median(r["live_kbytes_per_s"] for r in on_runs),
        "channels": on_runs[0]["channels"],
        "client": not args.no_client,
        "states": not args.no_states,
    }
    print(
        f"machine: nproc={info['nproc']} cpu={info['cpu']!r} python={info['python']} "
        f"loadavg before={info['load_avg_before']} after={info['load_avg_after']}"
    )
    print(
        f"{args.vehicles} vehicles hovering, median of {args.reps} x {args.duration_s:g} s: simulator "
        f"{off:.3f} core without --live, {on:.3f} with (one client on all {summary['channels']} channels, "
        f"{summary['live_msgs_per_s']:.0f} msgs/s, {summary['live_kbytes_per_s']:.0f} kB/s): "
        f"+{on - off:.3f} core = {100 * summary['live_cost_relative']:+.1f} %"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "runs": runs, "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
