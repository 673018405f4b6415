"""Benchmark: N daemons and the simulator sharing this machine (default 4 daemons).

Flies a fleet around a static target with real processes (simulator, ``flightd run`` per
vehicle, real MAVSDK and Zenoh on loopback), then reports per daemon:

- control-loop period jitter |period - 1/rate| (p50, p99, max) in ms,
- latency from a mocap sample of self arriving (time taken on the Zenoh thread) to the
  setpoint computed from it leaving through MAVSDK (p50, p99) in ms,
- data age: per setpoint sent, the age of the newest own sample it was computed from (a tick
  that got no new sample reuses the previous one, which the latency above does not count),
- compute time of one control tick (p99) in ms,
- how regular the own-mocap stream was where each daemon received it (interval deviation p99),
  and with ``--trigger mocap`` the lock (window hits and misses, phase error percentiles),
- resident memory (max VmRSS over the run) in MB and CPU use in % of one core.

Timing covers the flight from the end of take-off to the exit (tracking and landing); each
daemon prints it at exit as one JSON log line, which this script parses.

    python benchmarks/bench_daemon.py [--vehicles 4] [--track-s 40] [--mocap-hz 120]
        [--trigger timer|mocap] [--window-ms 1.5] [--hold-ms 1.0] [--rt-priority P]
        [--sim-rt-priority S] [--out DIR]

``--rt-priority P`` runs each daemon at SCHED_FIFO (control.realtime_priority) and the
simulator, which stands for a mocap system and autopilots on their own hardware, at P + 10.

Targets (issue #4): jitter p99 <= 2 ms at 100 Hz, latency p99 <= 5 ms, RSS <= 100 MB.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from sim.scenario.stack import Stack  # noqa: E402


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def cpu_s(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--track-s", type=float, default=40.0, help="seconds of tracking measured")
    ap.add_argument("--mocap-hz", type=float, default=120.0)
    ap.add_argument("--out", default=os.path.join(REPO, "runs", "bench-daemon"))
    ap.add_argument("--trigger", default="timer", choices=["timer", "mocap"], help="control.trigger")
    ap.add_argument("--rt-priority", type=int, default=0, help="control.realtime_priority (0 = off)")
    ap.add_argument(
        "--sim-rt-priority",
        type=int,
        default=None,
        help="the simulator's realtime_priority (default: --rt-priority + 10, 0 when that is 0)",
    )
    ap.add_argument("--window-ms", type=float, default=1.5, help="control.mocap_window_ms (trigger mocap)")
    ap.add_argument("--hold-ms", type=float, default=1.0, help="control.mocap_hold_ms (trigger mocap)")
    args = ap.parse_args(argv)
    n = args.vehicles
    sim_prio = args.sim_rt_priority
    if sim_prio is None:
        sim_prio = args.rt_priority + 10 if args.rt_priority > 0 else 0
    starts = [
        [2.0 * math.cos(a), 2.0 * math.sin(a), 0.0] for a in (0.3 + 2 * math.pi * k / n for k in range(n))
    ]
    out = os.path.join(args.out, time.strftime("%Y%m%dT%H%M%S", time.gmtime()))
    stack = Stack(
        out,
        [{"flavour": "px4", "start_enu_m": p} for p in starts],
        sim_cfg={"mocap": {"rate_hz": args.mocap_hz}, "realtime_priority": sim_prio},
        vehicle_cfg={
            "mission": {"autostart": True},
            "formation": {"target_distance_m": 1.5},
            "control": {
                "realtime_priority": args.rt_priority,
                "trigger": args.trigger,
                "mocap_window_ms": args.window_ms,
                "mocap_hold_ms": args.hold_ms,
            },
        },
    )
    results = {}
    try:
        stack.start()
        for sid in stack.sysids:
            stack.wait_mission(sid, "track", 180)
        pids = {sid: d.popen.pid for sid, d in stack.daemons.items()}
        cpu0 = {sid: cpu_s(pid) for sid, pid in pids.items()}
        t0 = time.monotonic()
        rss = {sid: 0.0 for sid in pids}
        while time.monotonic() - t0 < args.track_s:
            for sid, pid in pids.items():
                rss[sid] = max(rss[sid], rss_mb(pid))
            time.sleep(0.5)
        elapsed = time.monotonic() - t0
        cpu = {sid: 100.0 * (cpu_s(pid) - cpu0[sid]) / elapsed for sid, pid in pids.items()}
        sim_loop = (stack.sim_status() or {}).get("loop", {})
        for sid in stack.sysids:
            stack.stop_daemon(sid, timeout_s=90)
        for sid, d in stack.daemons.items():
            m = re.findall(r"vehicle \d+ timing: (\{.*\})", d.text())
            timing = json.loads(m[-1].replace("NaN", "null")) if m else {}
            results[sid] = {
                "rss_max_mb": round(rss[sid], 1),
                "cpu_pct": round(cpu[sid], 1),
                **timing,
                "exit": d.popen.returncode,
            }
    finally:
        stack.close()
    summary = {
        "vehicles": n,
        "mocap_hz": args.mocap_hz,
        "rt_priority": args.rt_priority,
        "sim_rt_priority": sim_prio,
        "window_ms": args.window_ms,
        "hold_ms": args.hold_ms,
        "sim_loop": sim_loop,
        "trigger": args.trigger,
        "track_s": args.track_s,
        "cores": os.cpu_count(),
        "per_daemon": results,
        "worst": {
            "jitter_p99_ms": max((r.get("jitter_p99_ms") or math.nan) for r in results.values()),
            "latency_p99_ms": max((r.get("latency_p99_ms") or math.nan) for r in results.values()),
            "rss_max_mb": max(r["rss_max_mb"] for r in results.values()),
            "mocap_interval_dev_p99_ms": max(
                (r.get("mocap_interval_dev_p99_ms") or math.nan) for r in results.values()
            ),
        },
        "out_dir": out,
    }
    print(json.dumps(summary, indent=2))
    w = summary["worst"]
    print(
        "\n| daemons | trigger | RT prio (daemon/sim) | mocap Hz | mocap interval dev p99 ms "
        "| jitter p99 ms (<= 2) | latency p99 ms (<= 5) | RSS MB (<= 100) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    row = [
        str(n),
        args.trigger,
        f"{args.rt_priority}/{sim_prio}",
        f"{args.mocap_hz:g}",
        f"{w['mocap_interval_dev_p99_ms']:.2f}",
        f"{w['jitter_p99_ms']:.2f}",
        f"{w['latency_p99_ms']:.2f}",
        f"{w['rss_max_mb']:.1f}",
    ]
    print("| " + " | ".join(row) + " |")
    with open(os.path.join(out, "bench.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
