"""CPU cost of the real-time simulator: ``python benchmarks/bench_sim.py [--duration-s 20]
[--counts 1,2,4,8]``.

For each vehicle count N it starts ``python -m sim.cli`` with N PX4 vehicles (physics 500 Hz,
telemetry at the default rates, mocap 120 Hz on Zenoh), arms them and commands a takeoff so
they hover in HOLD (position loop, eq. 5, and the attitude loop, eq. 16, both running), drains
the telemetry on the ports MAVSDK would listen on, then measures the simulator process's CPU
time (user + system, from /proc) over ``--duration-s`` of wall time. It also reads the loop's
own counters (skipped ticks, worst lag) from the STOPPED line. One extra run measures a single
idle (disarmed, on the ground) vehicle. Prints a table and the machine; ``--json`` writes them.
``--telemetry-preset px4-onboard`` gives every vehicle PX4's whole onboard stream set
(docs/simulator.md) instead of the default telemetry.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import platform
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as mav

from sim.cli import SimProcess

CLK_TCK = os.sysconf("SC_CLK_TCK")


def _free_ports(kind: int, n: int) -> list[int]:
    """``n`` different ``kind`` ports on 127.0.0.1 that were free a moment ago (the kernel may
    hand out a just-closed port again, so each is checked against the others)."""
    ports: list[int] = []
    while len(ports) < n:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in ports:
            ports.append(port)
    return ports


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid``."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def machine() -> dict:
    model = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "nproc": os.cpu_count(),
        "cpu": model,
        "python": platform.python_version(),
        "load_avg_before": os.getloadavg(),
    }


class Drain(threading.Thread):
    """Receives (and counts) everything the vehicles send, as MAVSDK's udpin sockets would."""

    def __init__(self, ports: list[int]):
        super().__init__(daemon=True)
        self.socks = []
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", p))
            s.setblocking(False)
            self.socks.append(s)
        self.count = 0
        self.stop = threading.Event()

    def run(self) -> None:
        import select

        while not self.stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], 0.1)
            for s in ready:
                while True:
                    try:
                        s.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    self.count += 1

    def close(self) -> None:
        self.stop.set()
        self.join(1.0)
        for s in self.socks:
            s.close()


def run_one(
    n: int, duration_s: float, fly: bool, workdir: Path, inner_loop: str = "paper", preset: str = "default"
) -> dict:
    udp = _free_ports(socket.SOCK_DGRAM, 2 * n)
    remote, local = udp[:n], udp[n:]
    plant = {} if inner_loop == "paper" else {"inner_loop": "px4", "airframe": {"preset": "default-1kg"}}
    cfg = {
        "vehicles": [
            {
                "start_enu_m": [3.0 * i, 0.0, 0.0],
                "mavlink_port": remote[i],
                "mavlink_local_port": local[i],
                "telemetry_preset": preset,
                **plant,
            }
            for i in range(n)
        ],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{_free_ports(socket.SOCK_STREAM, 1)[0]}"]},
        "status": {"print_period_s": 2.0},
    }
    drain = Drain(remote)
    drain.start()
    sim = SimProcess(cfg, workdir, name=f"bench{n}{'fly' if fly else 'idle'}").start()
    try:
        if fly:
            enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            for i in range(n):
                for cmd, p7 in (
                    (mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0),
                    (mav.MAV_CMD_NAV_TAKEOFF, float("nan")),
                ):
                    p1 = 1.0 if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM else 0.0
                    m = mav.MAVLink_command_long_message(i + 1, 1, cmd, 0, p1, 0, 0, 0, 0, 0, p7)
                    tx.sendto(m.pack(enc), ("127.0.0.1", local[i]))
                    time.sleep(0.05)
            tx.close()
            time.sleep(6.0)  # climb to MIS_TAKEOFF_ALT, then HOLD
        else:
            time.sleep(1.0)
        pid = sim.proc.pid
        c0, w0, m0 = cpu_s(pid), time.monotonic(), drain.count
        time.sleep(duration_s)
        c1, w1, m1 = cpu_s(pid), time.monotonic(), drain.count
    finally:
        rc = sim.stop()
        drain.close()
    out = sim.output()
    stats = {}
    for line in out.splitlines():
        if line.startswith("STOPPED "):
            stats = ast.literal_eval(line[len("STOPPED ") :])
    status = [line for line in out.splitlines() if line.startswith("STATUS ")]
    # every vehicle still armed and above 2 m at the last status line (HOLD after the takeoff)
    last = status[-1] if status else ""
    heights = [float(tok[2:]) for tok in last.split() if tok.startswith("z=")]
    flying = (not fly) or (last.count("/ARMED") == n and len(heights) == n and min(heights) > 2.0)
    return {
        "vehicles": n,
        "state": "hover (HOLD)" if fly else "idle",
        "telemetry_preset": preset,
        "cpu_core_fraction": (c1 - c0) / (w1 - w0),
        "telemetry_msgs_per_s": (m1 - m0) / (w1 - w0),
        "skipped_steps": stats.get("skipped_steps"),
        "late_ticks": stats.get("late_ticks"),
        "max_lag_ms": stats.get("max_lag_ms"),
        "drift_ms": stats.get("drift_ms"),
        "exit_code": rc,
        "took_off": flying,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--counts", default="1,2,4,8")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument(
        "--inner-loop",
        choices=("paper", "px4"),
        default="paper",
        help="px4: PX4's own inner loop, 1 kg preset",
    )
    ap.add_argument(
        "--telemetry-preset",
        choices=("default", "px4-onboard"),
        default="default",
        help="the vehicles' telemetry_preset (px4-onboard: PX4's onboard stream set)",
    )
    args = ap.parse_args()
    info = machine()
    results = []
    with tempfile.TemporaryDirectory() as d:
        tp = args.telemetry_preset
        results.append(run_one(1, args.duration_s, False, Path(d), args.inner_loop, tp))
        for n in [int(x) for x in args.counts.split(",")]:
            results.append(run_one(n, args.duration_s, True, Path(d), args.inner_loop, tp))
    info["load_avg_after"] = os.getloadavg()
    print(
        f"machine: nproc={info['nproc']} cpu={info['cpu']!r} python={info['python']} "
        f"loadavg before={info['load_avg_before']} after={info['load_avg_after']}"
    )
    print(
        f"{'N':>3} {'state':<13} {'CPU/core':>9} {'per veh':>8} {'tlm msg/s':>10} {'skipped':>8} "
        f"{'late':>6} {'max lag ms':>10} {'took off':>8}"
    )
    for r in results:
        print(
            f"{r['vehicles']:>3} {r['state']:<13} {r['cpu_core_fraction']:>9.3f} "
            f"{r['cpu_core_fraction'] / r['vehicles']:>8.3f} {r['telemetry_msgs_per_s']:>10.0f} "
            f"{r['skipped_steps']!s:>8} {r['late_ticks']!s:>6} {r['max_lag_ms']!s:>10} {r['took_off']!s:>8}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
