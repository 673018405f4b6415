"""Benchmark: CPU and memory of every daemon while a whole ``flightd sim`` mission flies.

Runs in the benchmark's main thread; the mission runs as its own ``flightd sim`` process tree
(the simulator and one ``flightd run`` per vehicle, real MAVSDK and Zenoh on loopback), exactly
as a user starts it, with the scenario's own defaults. While it flies, this script reads each
daemon's CPU time, per-thread CPU time and voluntary context switches from
``/proc/<pid>/task`` and its resident memory, twice a second. After the mission it takes the
tracking window from ``metrics.json`` (the simulation seconds between every vehicle tracking and
the land command; ``truth.json`` gives their wall-clock epoch) and reports over that window:

- CPU per daemon in % of one core, and per thread group with its wake-ups per second (the same
  grouping as ``bench_daemon.py``: the main thread runs the event loop, Zenoh's threads are
  ``rx-*``/``tx-*``/..., libmavsdk's native threads keep the name ``python``),
- the simulator's CPU,
- the largest resident memory of each daemon over the whole mission (MB),
- each daemon's own timing summary (its exit log line), and whether the mission passed.

    python benchmarks/bench_mission.py [configs/four-drones.yaml] [--out DIR]

Run it alone on the machine: CPU is shared with every other job. Targets (issue #15): CPU per
daemon <= 5 % of one core, RSS <= 80 MB.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "benchmarks"))
sys.path.insert(0, REPO)

from _host import children, cmdline, machine, process_name, rss_mb  # noqa: E402
from bench_daemon import cpu_s, print_thread_table, thread_cpu_s, thread_table  # noqa: E402

#: s between two reads of /proc
SAMPLE_PERIOD_S = 0.5
#: s the whole mission may take before it is interrupted
MISSION_TIMEOUT_S = 600.0


def sample(root: int) -> dict:
    """One read of every daemon and the simulator under ``root``: wall time, per pid the
    per-thread table, the process CPU and RSS."""
    out: dict = {"t": time.time(), "daemons": {}, "sim": None}
    for pid in children(root):
        name = process_name(cmdline(pid))
        if name is not None and name.startswith("uav"):
            out["daemons"][int(name[3:])] = {
                "pid": pid,
                "cpu_s": cpu_s(pid),
                "threads": thread_cpu_s(pid),
                "rss_mb": rss_mb(pid),
            }
        elif name == "sim":
            out["sim"] = {"pid": pid, "cpu_s": cpu_s(pid)}
    return out


def window_samples(samples: list[dict], t0: float, t1: float) -> tuple[dict, dict]:
    """The first sample at or after ``t0`` and the last at or before ``t1`` (wall seconds)."""
    inside = [s for s in samples if t0 <= s["t"] <= t1]
    if len(inside) < 2:
        raise SystemExit(f"fewer than two samples inside the tracking window [{t0:.1f}, {t1:.1f}]")
    return inside[0], inside[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario", nargs="?", default=os.path.join(REPO, "configs", "four-drones.yaml"))
    ap.add_argument(
        "--out", default=None, help="the mission's output folder (default: runs/bench-mission/<time>)"
    )
    args = ap.parse_args(argv)
    out = args.out or os.path.join(
        REPO, "runs", "bench-mission", time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    )
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    load0 = os.getloadavg()
    log_path = out.rstrip("/") + ".log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "flightd.cli", "sim", args.scenario, "--out", out],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=REPO,
        )
        samples: list[dict] = []
        rss_max: dict[int, float] = {}
        deadline = time.monotonic() + MISSION_TIMEOUT_S
        try:
            while proc.poll() is None:
                if time.monotonic() > deadline:
                    proc.send_signal(signal.SIGINT)
                    proc.wait(60)
                    raise SystemExit(f"the mission took more than {MISSION_TIMEOUT_S:g} s (see {log_path})")
                s = sample(proc.pid)
                for v, d in s["daemons"].items():
                    if not math.isnan(d["rss_mb"]):
                        rss_max[v] = max(rss_max.get(v, 0.0), d["rss_mb"])
                samples.append(s)
                time.sleep(SAMPLE_PERIOD_S)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(60)
    load1 = os.getloadavg()
    with open(os.path.join(out, "metrics.json")) as f:
        metrics = json.load(f)
    with open(os.path.join(out, "truth.json")) as f:
        epoch = float(json.load(f)["wall_epoch_s"])
    w0, w1 = metrics["window_s"]
    a, b = window_samples(samples, epoch + w0, epoch + w1)
    elapsed = b["t"] - a["t"]
    per_daemon = {}
    for v in sorted(b["daemons"]):
        if v not in a["daemons"]:
            continue
        da, db = a["daemons"][v], b["daemons"][v]
        timing = {}
        try:
            with open(os.path.join(out, f"uav{v}.log")) as f:
                m = re.findall(r"vehicle \d+ timing: (\{.*\})", f.read())
            timing = json.loads(m[-1].replace("NaN", "null")) if m else {}
        except OSError:
            pass
        per_daemon[v] = {
            "cpu_pct": round(100.0 * (db["cpu_s"] - da["cpu_s"]) / elapsed, 1),
            "cpu_threads": thread_table(da["threads"], db["threads"], elapsed, db["pid"]),
            "rss_max_mb": round(rss_max.get(v, math.nan), 1),
            **{k: timing.get(k) for k in ("jitter_p99_ms", "latency_p99_ms", "data_age_p99_ms")},
        }
    sim_cpu = math.nan
    if a["sim"] and b["sim"] and a["sim"]["pid"] == b["sim"]["pid"]:
        sim_cpu = round(100.0 * (b["sim"]["cpu_s"] - a["sim"]["cpu_s"]) / elapsed, 1)
    summary = {
        "scenario": args.scenario,
        "machine": machine(),
        "passed": metrics.get("passed"),
        "window_s": [w0, w1],
        "measured_s": round(elapsed, 1),
        "load_avg_start": [round(x, 2) for x in load0],
        "load_avg_end": [round(x, 2) for x in load1],
        "sim_cpu_pct": sim_cpu,
        "per_daemon": per_daemon,
        "worst": {
            "cpu_pct": max(d["cpu_pct"] for d in per_daemon.values()),
            "rss_max_mb": max(d["rss_max_mb"] for d in per_daemon.values()),
        },
        "out_dir": out,
    }
    print(json.dumps(summary, indent=2))
    print_thread_table(per_daemon)
    with open(os.path.join(out, "bench-mission.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return 0 if metrics.get("passed") else 1


if __name__ == "__main__":
    sys.exit(main())
