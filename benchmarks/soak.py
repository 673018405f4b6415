"""Soak benchmark: 4 vehicles for 10 minutes around a moving target, the full stack.

Runs on the caller's main thread (it starts the processes, which must die with the thread that
forked them: ``sim/scenario/stack.py``), with one sampler thread reading ``/proc``.

The simulator and one ``flightd run`` per vehicle (real MAVSDK and Zenoh on loopback), flown by
the scenario machinery of ``flightd sim`` (``sim/scenario/runner.py``): take-off, ``--duration``
seconds of surrounding a ground target on a seeded random walk, land. Then it reports:

- **tick lateness**: per daemon and per minute of tracking, the control-loop period jitter
  |period - 1/rate| (p99 and max, ms) from the flight log's ``/timing`` records (each one covers
  the last 6000 ticks, 60 s at 100 Hz, so one record per minute gives disjoint windows), against
  the stated p99 (``docs/daemon.md``, timing model: <= 2 ms at 100 Hz);
- **memory growth**: each daemon's resident memory (VmRSS) at the end of minute 1 of tracking
  against the end of the last minute (< 10 %); for runs shorter than 2 minutes the first mark is
  half-way;
- **separation**: collisions and the smallest 3-D distance between two vehicles over the whole
  run, from the simulator's ground truth (``sim/scenario/metrics.py``), against c
  (``planner.safety_distance_m``);
- **flight logs complete**: every MCAP file read back with the ``mcap`` library's stream reader
  (``mcap.stream_reader.StreamReader``) to its footer, every periodic topic recorded from the
  start of tracking up to the land command with no gap longer than 2 s, and no record dropped
  by the writer.

Exit status 0 when every one of those holds, 1 otherwise (2: the run could not be set up).

    python benchmarks/soak.py [--duration 600] [--seed 1] [--out DIR]

Results: ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import threading
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from _host import children, cmdline, cpu_model, process_name  # noqa: E402
from _host import rss_mb as _rss_mb  # noqa: E402

from flightd.errors import ConfigError  # noqa: E402
from flightd.io.portholders import PortInUse, check_free  # noqa: E402
from sim.scenario import runner  # noqa: E402
from sim.scenario.progress import Progress  # noqa: E402
from sim.scenario.scenario import parse_scenario  # noqa: E402

#: the stated control-loop jitter p99 at 100 Hz, ms (docs/daemon.md, timing model)
JITTER_P99_TARGET_MS = 2.0
#: the largest resident-memory growth allowed from minute 1 to the last minute
RSS_GROWTH_MAX_FRAC = 0.10
#: longest gap (s) allowed between two records of one periodic topic while tracking
TOPIC_GAP_MAX_S = 2.0
#: topics written on events, not periodically: not judged for gaps
EVENT_TOPICS = {"/events"}
#: how often the sampler reads /proc (s)
SAMPLE_PERIOD_S = 1.0


def soak_scenario(duration_s: float, seed: int) -> dict:
    """Four PX4 drones around a ground target wandering at 0.3 m/s inside a 6 m square; the
    formation of configs/four-drones.yaml (d_iT 1.5 m, c 1 m), at real-time priority as the
    timing targets state (docs/daemon.md)."""
    return {
        "name": "soak",
        "description": "4 vehicles around a random-walk target, long run (benchmarks/soak.py)",
        "duration_s": duration_s,
        "vehicles": [
            {"autopilot": "px4", "start_m": [3.15, 0.56, 0.0], "yaw_deg": 190},
            {"autopilot": "px4", "start_m": [1.6, 2.77, 0.0], "yaw_deg": 240},
            {"autopilot": "px4", "start_m": [-3.01, -1.09, 0.0], "yaw_deg": 20},
            {"autopilot": "px4", "start_m": [0.56, -3.15, 0.0], "yaw_deg": 100},
        ],
        "fleet": {
            "formation": {
                "target_distance_m": 1.5,
                "circling_rate_rad_s": 0.2,
                "direction": "ccw",
                "altitude_m": 1.5,
            },
            "planner": {"safety_distance_m": 1.0},
            "control": {"realtime_priority": 20},
        },
        "target": {
            "kind": "random_walk",
            "seed": seed,
            "speed_m_s": 0.3,
            "max_turn_rate_rad_s": 0.3,
            "bounds_m": [[-3.0, 3.0], [-3.0, 3.0]],
            "start_m": [0.0, 0.0, 0.0],
        },
        "sim": {"realtime_priority": 30},
        "criteria": {"target_distance_rms_max_m": 0.4, "settle_distance_tol_m": 0.45},
    }


# ---- /proc ----------------------------------------------------------------------------------


class Sampler(threading.Thread):
    """Every SAMPLE_PERIOD_S: the RSS (MB) of each child process of this one (the simulator and
    the daemons) and the load average, as ``(monotonic_s, {name: rss_mb}, load1)``."""

    def __init__(self):
        super().__init__(name="soak-sampler", daemon=True)
        self.samples: list[tuple[float, dict[str, float], float]] = []
        self.stop = threading.Event()
        self._names: dict[int, str | None] = {}

    def run(self) -> None:
        me = os.getpid()
        while not self.stop.is_set():
            rss = {}
            for pid in children(me):
                if pid not in self._names:
                    self._names[pid] = process_name(cmdline(pid))
                name = self._names[pid]
                if name is not None:
                    v = _rss_mb(pid)
                    if math.isfinite(v):
                        rss[name] = v
            self.samples.append((time.monotonic(), rss, os.getloadavg()[0]))
            self.stop.wait(SAMPLE_PERIOD_S)

    def rss_at(self, name: str, t_s: float, span_s: float = 10.0) -> float:
        """Median RSS (MB) of ``name`` over the ``span_s`` before monotonic ``t_s``."""
        vals = sorted(r[name] for t, r, _ in self.samples if t_s - span_s <= t <= t_s and name in r)
        return vals[len(vals) // 2] if vals else math.nan

    def load(self, t0_s: float, t1_s: float) -> tuple[float, float]:
        """Mean and largest 1-minute load average between two monotonic times."""
        vals = [load for t, _, load in self.samples if t0_s <= t <= t1_s]
        return (sum(vals) / len(vals), max(vals)) if vals else (math.nan, math.nan)


class MarkingProgress(Progress):
    """The runner's progress output, also noting (monotonic) when every vehicle tracks and when
    the land command went out."""

    def __init__(self):
        super().__init__(interactive=False)
        self.tracking_s = math.nan
        self.land_s = math.nan

    def message(self, line: str) -> None:
        if "all vehicles tracking" in line:
            self.tracking_s = time.monotonic()
        elif line.endswith("] land"):
            self.land_s = time.monotonic()
        super().message(line)

    def status(self, line: str) -> None:
        # one status line every 10 s is enough in a 10-minute log
        if int(time.monotonic()) % 10 == 0:
            super().status(line)


# ---- flight logs ----------------------------------------------------------------------------


def read_log(path: str) -> tuple[list[tuple[str, int, bytes]], bool, str]:
    """Every message of one MCAP file through the mcap stream reader: ``(topic, log_time_ns,
    data)``, whether the footer was reached, and the reader's error ("" when none)."""
    from mcap.records import Channel, Footer, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    out: list[tuple[str, int, bytes]] = []
    footer = False
    error = ""
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    out.append((topics[rec.channel_id], rec.log_time, rec.data))
                elif isinstance(rec, Footer):
                    footer = True
        except Exception as e:  # a cut or corrupt file: what came before is still reported
            error = f"{type(e).__name__}: {e}"
    return out, footer, error


def judge_logs(files: list[str], track_wall_s: float, land_wall_s: float) -> dict:
    """One vehicle's flight logs: completeness and the per-minute timing windows."""
    msgs: list[tuple[str, int, bytes]] = []
    problems: list[str] = []
    for p in files:
        m, footer, err = read_log(p)
        msgs.extend(m)
        if err:
            problems.append(f"{os.path.basename(p)}: stream reader: {err}")
        if not footer:
            problems.append(f"{os.path.basename(p)}: no footer")
    by_topic: dict[str, list[float]] = {}
    for topic, t_ns, _ in msgs:
        by_topic.setdefault(topic, []).append(t_ns * 1e-9)
    topics = {}
    for topic, ts in sorted(by_topic.items()):
        ts.sort()
        inside = [t for t in ts if track_wall_s <= t <= land_wall_s]
        gaps = [b - a for a, b in zip([track_wall_s, *inside], [*inside, land_wall_s], strict=True)]
        topics[topic] = {
            "messages": len(ts),
            "last_after_land_s": round(ts[-1] - land_wall_s, 3),
            "max_gap_tracking_s": round(max(gaps), 3),
        }
        if topic in EVENT_TOPICS:
            continue
        # the gaps include the one from the last record to the land command: a topic that ends
        # with the tracking (the planner's) is complete when it lasted up to it
        if max(gaps) > TOPIC_GAP_MAX_S:
            problems.append(f"{topic}: a gap of {max(gaps):.2f} s while tracking (up to the land command)")
    timing = []
    for topic, t_ns, data in msgs:
        if topic == "/timing":
            try:
                timing.append((t_ns * 1e-9, json.loads(data)))
            except ValueError:
                problems.append("/timing: a record that is not JSON")
    timing.sort(key=lambda x: x[0])
    dropped = max((rec.get("flight_log_dropped", 0) or 0 for _, rec in timing), default=0)
    encode_errors = max((rec.get("flight_log_encode_errors", 0) or 0 for _, rec in timing), default=0)
    if dropped or encode_errors:
        problems.append(f"flight-log writer dropped {dropped} records, {encode_errors} encode errors")
    # disjoint ~60 s windows: one /timing record per minute of tracking, and the last one
    windows = []
    mark = track_wall_s + 60.0
    inside = [(t, r) for t, r in timing if track_wall_s < t <= land_wall_s]
    for t, rec in inside:
        if t >= mark:
            windows.append((t, rec))
            mark = t + 60.0
    if inside and (not windows or inside[-1][0] - windows[-1][0] > 30.0):
        windows.append(inside[-1])
    minutes = [
        {
            "at_s": round(t - track_wall_s, 1),
            "ticks": rec.get("ticks"),
            "jitter_p99_ms": rec.get("jitter_p99_ms"),
            "jitter_max_ms": rec.get("jitter_max_ms"),
            "latency_p99_ms": rec.get("latency_p99_ms"),
            "overruns": rec.get("overruns"),
        }
        for t, rec in windows
    ]
    return {
        "files": [os.path.basename(p) for p in files],
        "messages": len(msgs),
        "topics": topics,
        "minutes": minutes,
        "flight_log_dropped": dropped,
        "problems": problems,
    }


def _num(v) -> float:
    return float(v) if isinstance(v, int | float) else math.nan


# ---- the run --------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of tracking (default 600)")
    ap.add_argument("--seed", type=int, default=1, help="the target's random-walk seed")
    ap.add_argument("--out", default=None, help="run folder (default runs/soak-<UTC time>)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0):
        print(f"--duration must be a positive number of seconds, got {args.duration}", file=sys.stderr)
        return 2
    out = os.path.abspath(
        args.out or os.path.join(REPO, "runs", f"soak-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}")
    )
    try:
        sc = parse_scenario(soak_scenario(args.duration, args.seed), "<soak>")
        ports = runner.Ports.allocate(len(sc.vehicles))
        files = runner.write_configs(sc, out, ports)
        probs = runner.validate_generated(files)
        if probs:
            raise ConfigError(probs)
        check_free(ports.listed())
    except ConfigError as e:
        for f, k, why in e.problems:
            print(f"{f}: {k}: {why}" if k else f"{f}: {why}", file=sys.stderr)
        return 2
    except PortInUse as e:
        print(f"refusing to start: {e}", file=sys.stderr)
        return 2
    print(f"[soak] {len(sc.vehicles)} vehicles, {args.duration:g} s of tracking, output in {out}", flush=True)
    load_before = os.getloadavg()
    sampler = Sampler()
    sampler.start()
    progress = MarkingProgress()
    t_begin = time.monotonic()
    try:
        times, _procs, info = runner.fly(sc, files, ports, stop_event=threading.Event(), progress=progress)
    finally:
        sampler.stop.set()
        sampler.join(5.0)
    t_end = time.monotonic()
    m = runner.evaluate(sc, files, times, info)
    with open(os.path.join(out, "metrics.json"), "w", encoding="utf-8") as f:
        json.dump(m, f, indent=2)

    ids = [v.sysid for v in sc.vehicles]
    c_m = float(sc.fleet["planner"]["safety_distance_m"])
    failures: list[str] = []
    if info.get("error"):
        failures.append(f"mission: {info['error']}")
    bad_exit = {k: v for k, v in info.get("exit_codes", {}).items() if v != 0}
    if bad_exit:
        failures.append(f"processes exited with non-zero status: {bad_exit}")

    # memory: end of minute 1 (or half-way in a short run) against the end of tracking
    t_track, t_land = progress.tracking_s, progress.land_s
    first_mark = t_track + min(60.0, 0.5 * args.duration)
    memory = {}
    for name in [f"uav{i}" for i in ids] + ["sim"]:
        a, b = sampler.rss_at(name, first_mark), sampler.rss_at(name, t_land)
        growth = (b - a) / a if a > 0 else math.nan
        memory[name] = {
            "rss_minute1_mb": round(a, 1),
            "rss_end_mb": round(b, 1),
            "growth_pct": round(100 * growth, 2),
        }
        if name != "sim" and not growth < RSS_GROWTH_MAX_FRAC:
            failures.append(f"{name}: resident memory grew {100 * growth:.1f} % ({a:.1f} -> {b:.1f} MB)")

    # separation, from ground truth over the whole record
    if m.get("collisions"):
        failures.append(f"{m['collisions']} collisions")
    if not _num(m.get("min_separation_m")) > c_m:
        failures.append(f"min separation {m.get('min_separation_m')} m not above c = {c_m:g} m")

    # flight logs and tick lateness
    logs = runner.flight_log_files(out, ids)
    per_vehicle = {}
    for vid in ids:
        j = judge_logs(logs.get(vid, []), times.all_tracking, times.land_cmd)
        if not j["files"]:
            j["problems"].append("no flight log")
        per_vehicle[vid] = j
        failures += [f"uav{vid} flight log: {p}" for p in j["problems"]]
        for w in j["minutes"]:
            p99 = _num(w["jitter_p99_ms"])
            if not p99 <= JITTER_P99_TARGET_MS:
                failures.append(f"uav{vid}: jitter p99 {p99:.2f} ms in the minute ending at {w['at_s']} s")
        if not j["minutes"]:
            failures.append(f"uav{vid}: no /timing record while tracking")
    p99s = [_num(w["jitter_p99_ms"]) for j in per_vehicle.values() for w in j["minutes"]]
    maxes = [_num(w["jitter_max_ms"]) for j in per_vehicle.values() for w in j["minutes"]]
    lat99 = [_num(w["latency_p99_ms"]) for j in per_vehicle.values() for w in j["minutes"]]
    load_mean, load_max = sampler.load(t_track, t_land)
    summary = {
        "duration_s": args.duration,
        "seed": args.seed,
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(time.time() - (t_end - t_begin))),
        "wall_s": round(t_end - t_begin, 1),
        "tracking_s": round(t_land - t_track, 1),
        "machine": {
            "cores": os.cpu_count(),
            "cpu": cpu_model(),
            "python": platform.python_version(),
            "load_before": [round(x, 2) for x in load_before],
            "load_tracking_mean": round(load_mean, 2),
            "load_tracking_max": round(load_max, 2),
        },
        "jitter_p99_ms_worst_minute": max(p99s, default=math.nan),
        "jitter_p99_ms_range": [min(p99s, default=math.nan), max(p99s, default=math.nan)],
        "jitter_max_ms_worst": max(maxes, default=math.nan),
        "latency_p99_ms_worst_minute": max(lat99, default=math.nan),
        "memory": memory,
        "collisions": m.get("collisions"),
        "min_separation_m": m.get("min_separation_m"),
        "safety_distance_m": c_m,
        "formation": {
            k: m.get(k)
            for k in (
                "target_distance_rms_m",
                "spacing_error_max_deg",
                "max_heading_error_deg",
                "settle_time_s",
            )
        },
        "flight_logs": per_vehicle,
        "failures": failures,
        "passed": not failures,
        "out_dir": out,
    }
    with open(os.path.join(out, "soak.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps({k: v for k, v in summary.items() if k != "flight_logs"}, indent=2))
    for vid, j in per_vehicle.items():
        mins = ", ".join(f"{_num(w['jitter_p99_ms']):.2f}" for w in j["minutes"])
        print(f"[soak] uav{vid}: {j['messages']} log records, jitter p99 per minute (ms): {mins}")
    print("[soak] " + ("passed" if not failures else "NOT passed:\n  " + "\n  ".join(failures)))
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
