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
- resident memory (max VmRSS over the run) in MB and CPU use in % of one core, in total and
  per thread group with its wake-ups per second (user + system time and voluntary context
  switches of each task in ``/proc/<pid>/task`` over the tracking window, grouped by the
  kernel's thread name: the daemon names its Python threads, ``flightd-control`` and so on;
  Zenoh's are ``rx-*``, ``tx-*``, ``net-*``, ``acc-*``; MAVSDK's native threads keep the
  process name ``python``; the main thread runs the event loop), so the profile is repeatable.

With ``--py-spy DIR`` the first daemon is sampled by py-spy (``record --native --threads``,
idle frames off) over the tracking window, its collapsed stacks in ``DIR/stacks.txt``
(``pip install py-spy``). py-spy stops the process for each sample: take the timing figures
from a run without it. With ``--perf DIR`` Linux perf samples it instead (999 Hz, no call
graph, far lighter than py-spy): ``perf report -i DIR/perf.data --sort tid,dso,sym`` shows
which thread spends its time in the interpreter, in which native library or in the kernel.

Timing covers the flight from the end of take-off to the exit (tracking and landing); each
daemon prints it at exit as one JSON log line, which this script parses.

    python benchmarks/bench_daemon.py [--vehicles 4] [--track-s 40] [--mocap-hz 120]
        [--trigger timer|mocap] [--window-ms 1.5] [--hold-ms 1.0] [--jitter-budget-ms B] [--rt-priority P]
        [--slice-us US] [--sim-rt-priority S] [--out DIR] [--py-spy DIR] [--py-spy-rate HZ]
        [--perf DIR] [--under-unit [--unit-property KEY=VALUE ...]] [--floor]
        [--sim-telemetry default|px4-onboard]

``--sim-telemetry px4-onboard`` gives the simulated vehicles PX4's whole onboard stream set
(what a real PX4 sends a companion computer on its onboard link; docs/simulator.md), so the
daemons' libmavsdk threads parse what they would on a real vehicle until the daemon's interval
requests turn off what it does not read.

``--rt-priority P`` runs each daemon at SCHED_FIFO (control.realtime_priority) and the
simulator, which stands for a mocap system and autopilots on their own hardware, at P + 10.

``--under-unit`` starts each daemon with ``systemd-run`` under the shipped unit's ``[Service]``
settings (``tests.helpers.unit_service_properties``: its sandbox, system-call filter, limits and
``Nice=``), as systemd starts it on a vehicle; it needs a running systemd and root.
``--unit-property KEY=VALUE`` (repeatable) adds a setting after those, e.g. a stand-in where the
manager cannot apply one of the unit's.

``--floor`` starts ``benchmarks/floor_daemon.py`` in place of each daemon, with the same vehicle
file: the daemon's Zenoh session, subscriptions, MAVSDK connection, priorities and message rates
with no flightd work, so its CPU per thread is the floor under a daemon's
(docs/performance.md); it reports its latency and no other timing figure.

Targets (issue #4): jitter p99 <= 2 ms at 100 Hz, latency p99 <= 5 ms, RSS <= 100 MB.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from _host import rss_mb  # noqa: E402

from flightd.config_keys import KEY_BY_PATH  # noqa: E402
from sim.scenario.stack import Stack, log_text, spawn_logged  # noqa: E402
from tests.helpers import unit_main_pid, unit_property, unit_run_argv  # noqa: E402

_JITTER_BUDGET_DEFAULT_MS = KEY_BY_PATH["control.mocap_jitter_budget_ms"].default


def cpu_s(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def thread_cpu_s(pid: int) -> dict[int, tuple[str, float, int]]:
    """tid -> (thread name, user + system CPU seconds, voluntary context switches) of every
    thread of ``pid`` (from ``/proc/<pid>/task``); a thread that ended meanwhile is left out.
    A voluntary switch is the thread going to sleep (a wait, a poll, a lock): one per wake-up."""
    out: dict[int, tuple[str, float, int]] = {}
    tck = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                raw = f.read()
            with open(f"/proc/{pid}/task/{tid}/status") as f:
                vol = next(int(ln.split()[1]) for ln in f if ln.startswith("voluntary_ctxt_switches"))
            name = raw[raw.index("(") + 1 : raw.rindex(")")]
            fields = raw.rsplit(")", 1)[1].split()
            out[int(tid)] = (name, (int(fields[11]) + int(fields[12])) / tck, vol)
        except (OSError, ValueError, IndexError, StopIteration):
            continue
    return out


def thread_group(name: str) -> str:
    """A thread name with its instance number dropped (``rx-3`` -> ``rx-*``), so that the
    threads of one pool add up."""
    return re.sub(r"[-_:]?\d+$", "-*", name) if re.search(r"\d+$", name) else name


def thread_table(before: dict, after: dict, elapsed_s: float, pid: int) -> dict[str, dict]:
    """Per thread group over ``elapsed_s``: ``cpu_pct`` (% of one core), ``wakeups_hz``
    (voluntary context switches per second) and ``threads``; threads born during the window
    count from zero. The main thread (tid == pid) runs the event loop."""
    groups: dict[str, dict] = {}
    for tid, (name, t1, v1) in after.items():
        _, t0, v0 = before.get(tid, (name, 0.0, 0))
        g = "main (event loop)" if tid == pid else thread_group(name)
        row = groups.setdefault(g, {"cpu_pct": 0.0, "wakeups_hz": 0.0, "threads": 0})
        row["cpu_pct"] += 100.0 * (t1 - t0) / elapsed_s
        row["wakeups_hz"] += (v1 - v0) / elapsed_s
        row["threads"] += 1
    for row in groups.values():
        row["cpu_pct"] = round(row["cpu_pct"], 2)
        row["wakeups_hz"] = round(row["wakeups_hz"], 1)
    return dict(sorted(groups.items(), key=lambda kv: -kv[1]["cpu_pct"]))


class UnitDaemon:
    """One ``flightd run`` started by ``systemd-run`` under the unit's ``[Service]`` settings
    (``--under-unit``): its main pid, its log and its exit, read from systemd."""

    def __init__(self, unit: str, log_path: str, pid: int):
        self.unit, self.log_path, self.pid = unit, log_path, pid
        self.returncode: int | None = None

    @classmethod
    def start(cls, config: str, out_dir: str, sid: int, extra: list[str]) -> UnitDaemon:
        unit = f"flightd-bench-{os.getpid()}-{sid}"
        log_path = os.path.join(out_dir, f"daemon{sid}.log")
        # RemainAfterExit: the exit status stays readable until the unit is stopped (stop())
        argv = unit_run_argv(unit, config, log_path, out_dir, ["RemainAfterExit=yes", *extra])
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise SystemExit(f"--under-unit: systemd-run failed: {r.stderr.strip()}")
        pid = unit_main_pid(unit, "flightd.cli")  # once it runs flightd: the sandbox is set by then
        if not pid:
            subprocess.run(["systemctl", "stop", unit], capture_output=True, timeout=90)
            raise SystemExit(f"--under-unit: {unit} runs no flightd after 30 s")
        return cls(unit, log_path, pid)

    def text(self) -> str:
        return log_text(self.log_path)

    def stop(self, timeout_s: float) -> None:
        """SIGTERM to the main process (the daemon lands and exits), its exit status read while
        the unit remains (``RemainAfterExit=yes``), then ``systemctl stop``; once."""
        if self.returncode is not None:
            return
        self.returncode = -1  # unless an exit is seen below
        subprocess.run(
            ["systemctl", "kill", "--kill-whom=main", "--signal=SIGTERM", self.unit],
            capture_output=True,
            timeout=30,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if int(unit_property(self.unit, "ExecMainExitTimestampMonotonic") or 0) > 0:
                code = unit_property(self.unit, "ExecMainCode")
                status = unit_property(self.unit, "ExecMainStatus")
                if code == "1" and status.isdigit():  # CLD_EXITED: status is the exit code
                    self.returncode = int(status)
                elif status.isdigit():  # killed or dumped: status is the signal, as Popen says it
                    self.returncode = -int(status)
                break
            time.sleep(0.2)
        subprocess.run(["systemctl", "stop", self.unit], capture_output=True, timeout=timeout_s)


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
    ap.add_argument(
        "--slice-us", type=int, default=0, help="control.slice_us, time slice at normal priority (0 = off)"
    )
    ap.add_argument("--window-ms", type=float, default=1.5, help="control.mocap_window_ms (trigger mocap)")
    ap.add_argument("--hold-ms", type=float, default=1.0, help="control.mocap_hold_ms (trigger mocap)")
    ap.add_argument(
        "--jitter-budget-ms",
        type=float,
        default=_JITTER_BUDGET_DEFAULT_MS,
        help="control.mocap_jitter_budget_ms (trigger mocap; 0 = the fixed hold; default: the "
        "daemon's default, %(default)s)",
    )
    ap.add_argument(
        "--py-spy",
        default=None,
        metavar="DIR",
        help="sample the first daemon with py-spy (--native, idle frames off) while tracking",
    )
    ap.add_argument("--py-spy-rate", type=int, default=100, help="py-spy samples per second")
    ap.add_argument(
        "--perf",
        metavar="DIR",
        help="sample the first daemon with Linux perf (no call graph) over the window: DIR/perf.data",
    )
    ap.add_argument(
        "--under-unit",
        action="store_true",
        help="start each daemon with systemd-run under the unit's [Service] settings (needs systemd, root)",
    )
    ap.add_argument(
        "--unit-property",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="with --under-unit: one more systemd-run property, after the unit's (repeatable)",
    )
    ap.add_argument(
        "--floor",
        action="store_true",
        help="run benchmarks/floor_daemon.py per vehicle instead of flightd run: the required "
        "libraries at a tracking daemon's message rates, with no flightd work (the vehicles stay "
        "on the ground; of the timing figures only its latency)",
    )
    ap.add_argument(
        "--zenoh-router",
        action="store_true",
        help="the simulator's Zenoh session in router mode and each daemon a client of it (one link "
        "per daemon) instead of the peer mesh",
    )
    ap.add_argument("--floor-settle-s", type=float, default=5.0, help="with --floor: seconds after ready")
    ap.add_argument(
        "--sim-telemetry",
        choices=("default", "px4-onboard"),
        default="default",
        help="the simulated vehicles' telemetry_preset (px4-onboard: PX4's onboard stream set, "
        "what a real PX4 sends a companion computer; docs/simulator.md)",
    )
    args = ap.parse_args(argv)
    if args.unit_property and not args.under_unit:
        ap.error("--unit-property needs --under-unit")
    if args.floor and (args.under_unit or args.py_spy or args.perf):
        ap.error("--floor runs alone (no --under-unit, --py-spy or --perf)")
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
        [{"flavour": "px4", "start_enu_m": p, "telemetry_preset": args.sim_telemetry} for p in starts],
        sim_cfg={"mocap": {"rate_hz": args.mocap_hz}, "realtime_priority": sim_prio},
        vehicle_cfg={
            "mission": {"autostart": True},
            "formation": {"target_distance_m": 1.5},
            "control": {
                "realtime_priority": args.rt_priority,
                "slice_us": args.slice_us,
                "trigger": args.trigger,
                "mocap_window_ms": args.window_ms,
                "mocap_hold_ms": args.hold_ms,
                "mocap_jitter_budget_ms": args.jitter_budget_ms,
            },
        },
    )
    if args.zenoh_router:
        use_zenoh_router(stack)
    results = {}
    units: dict[int, UnitDaemon] = {}
    try:
        if args.under_unit:
            stack.start(daemons=False)
            for i, sid in enumerate(stack.sysids):
                units[sid] = UnitDaemon.start(stack.vehicle_yamls[i], out, sid, args.unit_property)
        elif args.floor:
            stack.start(daemons=False)
            start_floors(stack, out, args.floor_settle_s)
        else:
            stack.start()
        if not args.floor:
            for sid in stack.sysids:
                stack.wait_mission(sid, "track", 180)
        if units:
            pids = {sid: u.pid for sid, u in units.items()}
        else:
            pids = {sid: d.popen.pid for sid, d in stack.daemons.items()}
        spy = None
        if args.py_spy:
            spy = start_py_spy(args.py_spy, pids[stack.sysids[0]], args.track_s, args.py_spy_rate)
        perf = start_perf(args.perf, pids[stack.sysids[0]]) if args.perf else None
        cpu0 = {sid: cpu_s(pid) for sid, pid in pids.items()}
        th0 = {sid: thread_cpu_s(pid) for sid, pid in pids.items()}
        sim_pid = stack.sim.popen.pid if stack.sim is not None else None
        sim_cpu0 = cpu_s(sim_pid) if sim_pid else math.nan
        load0 = os.getloadavg()
        t0 = time.monotonic()
        rss = {sid: 0.0 for sid in pids}
        while time.monotonic() - t0 < args.track_s:
            for sid, pid in pids.items():
                rss[sid] = max(rss[sid], rss_mb(pid))
            time.sleep(0.5)
        elapsed = time.monotonic() - t0
        cpu = {sid: 100.0 * (cpu_s(pid) - cpu0[sid]) / elapsed for sid, pid in pids.items()}
        threads = {sid: thread_table(th0[sid], thread_cpu_s(pid), elapsed, pid) for sid, pid in pids.items()}
        sim_cpu = 100.0 * (cpu_s(sim_pid) - sim_cpu0) / elapsed if sim_pid else math.nan
        load1 = os.getloadavg()
        if spy is not None:
            finish_py_spy(spy)
        if perf is not None:
            finish_perf(perf)
        sim_loop = (stack.sim_status() or {}).get("loop", {})
        for sid in stack.sysids:
            if units:
                units[sid].stop(timeout_s=90)
            else:
                stack.stop_daemon(sid, timeout_s=90)
        for sid in stack.sysids:
            d = units.get(sid) or stack.daemons[sid]
            m = re.findall(r"vehicle \d+ timing: (\{.*\})", d.text())
            timing = json.loads(m[-1].replace("NaN", "null")) if m else {}
            results[sid] = {
                "rss_max_mb": round(rss[sid], 1),
                "cpu_pct": round(cpu[sid], 1),
                "cpu_threads": threads[sid],
                **timing,
                "exit": units[sid].returncode if units else d.popen.returncode,
            }
    finally:
        for u in units.values():
            u.stop(timeout_s=90)
        stack.close()
    summary = {
        "vehicles": n,
        "mocap_hz": args.mocap_hz,
        "rt_priority": args.rt_priority,
        "slice_us": args.slice_us,
        "sim_rt_priority": sim_prio,
        "window_ms": args.window_ms,
        "hold_ms": args.hold_ms,
        "jitter_budget_ms": args.jitter_budget_ms,
        "sim_loop": sim_loop,
        "trigger": args.trigger,
        "under_unit": {"extra_properties": args.unit_property} if args.under_unit else None,
        "floor": args.floor,
        "sim_telemetry": args.sim_telemetry,
        "track_s": args.track_s,
        "cores": os.cpu_count(),
        "load_avg_start": [round(x, 2) for x in load0],
        "load_avg_end": [round(x, 2) for x in load1],
        "sim_cpu_pct": round(sim_cpu, 1),
        "per_daemon": results,
        "worst": {
            "jitter_p99_ms": max((r.get("jitter_p99_ms") or math.nan) for r in results.values()),
            "latency_p99_ms": max((r.get("latency_p99_ms") or math.nan) for r in results.values()),
            "rss_max_mb": max(r["rss_max_mb"] for r in results.values()),
            "cpu_pct": max(r["cpu_pct"] for r in results.values()),
            "data_age_p99_ms": max((r.get("data_age_p99_ms") or math.nan) for r in results.values()),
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
    print_thread_table(results)
    with open(os.path.join(out, "bench.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return 0


def use_zenoh_router(stack: Stack) -> None:
    """``--zenoh-router``: rewrite the run's files so that the simulator's session routes and each
    daemon is a client with the simulator's endpoint as its only link."""
    with open(stack.sim_yaml) as f:
        sim = yaml.safe_load(f)
    sim["zenoh"]["mode"] = "router"
    with open(stack.sim_yaml, "w") as f:
        yaml.safe_dump(sim, f, sort_keys=False)
    for path in stack.vehicle_yamls:
        with open(path) as f:
            v = yaml.safe_load(f)
        v["zenoh"].update(mode="client", listen=[], connect=list(sim["zenoh"]["listen"]))
        with open(path, "w") as f:
            yaml.safe_dump(v, f, sort_keys=False)


def start_floors(stack: Stack, out_dir: str, settle_s: float, timeout_s: float = 90.0) -> None:
    """``--floor``: one ``floor_daemon.py`` per vehicle, with the vehicle's file, in place of its
    daemon (stopped and logged as the daemons are); returns ``settle_s`` after the last printed
    ``floor ready`` (its stream-rate requests answered by then)."""
    floor = os.path.join(REPO, "benchmarks", "floor_daemon.py")
    for i, sid in enumerate(stack.sysids):
        argv = [sys.executable, floor, stack.vehicle_yamls[i]]
        stack.daemons[sid] = spawn_logged(f"floor{sid}", argv, out_dir)
    deadline = time.monotonic() + timeout_s
    for sid, proc in stack.daemons.items():
        while "floor ready" not in proc.text():
            if not proc.alive():
                raise SystemExit(f"--floor: vehicle {sid}'s floor process exited: {proc.text()[-2000:]}")
            if time.monotonic() > deadline:
                raise SystemExit(f"--floor: vehicle {sid}'s floor process not ready in {timeout_s:g} s")
            time.sleep(0.1)
    time.sleep(settle_s)


def print_thread_table(results: dict) -> None:
    """CPU per thread group (% of one core) and wake-ups per second, one column per daemon."""
    sids = sorted(results)
    total: dict[str, float] = {}
    for sid in sids:
        for g, row in results[sid].get("cpu_threads", {}).items():
            total[g] = total.get(g, 0.0) + row["cpu_pct"]
    print("\n| thread (count) | " + " | ".join(f"uav{sid} CPU % / wake-ups/s" for sid in sids) + " |")
    print("|---|" + "---|" * len(sids))
    for g in sorted(total, key=lambda g: -total[g]):
        rows = [results[sid].get("cpu_threads", {}).get(g) for sid in sids]
        count = max((r["threads"] for r in rows if r), default=0)
        cells = [f"{r['cpu_pct']:.2f} / {r['wakeups_hz']:.0f}" if r else "—" for r in rows]
        print(f"| {g} ({count}) | " + " | ".join(cells) + " |")
    print("| **process** | " + " | ".join(f"**{results[sid]['cpu_pct']:.1f}**" for sid in sids) + " |")


def start_py_spy(out_dir: str, pid: int, duration_s: float, rate_hz: int):
    """py-spy sampling ``pid`` (native frames, idle frames off, every thread) for
    ``duration_s``; writes ``stacks.txt`` (collapsed stacks, one per line with its count)."""
    exe = shutil.which("py-spy")
    if exe is None:
        raise SystemExit("--py-spy: py-spy is not installed (pip install py-spy)")
    os.makedirs(out_dir, exist_ok=True)
    common = ["--pid", str(pid), "--duration", str(int(duration_s)), "--rate", str(rate_hz)]
    common += ["--native", "--threads"]
    return [
        subprocess.Popen(
            [exe, "record", *common, "--format", fmt, "--output", os.path.join(out_dir, name)],
            stdout=subprocess.DEVNULL,
            stderr=open(os.path.join(out_dir, name + ".log"), "w"),
        )
        for fmt, name in (("raw", "stacks.txt"),)
    ]


def finish_py_spy(procs) -> None:
    for p in procs:
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.terminate()
            p.wait(timeout=10)


def start_perf(out_dir: str, pid: int) -> subprocess.Popen:
    """Linux ``perf record`` of every thread of ``pid`` at 999 samples per second, no call graph
    (so it costs the daemon little); ``perf report -i DIR/perf.data --sort tid,dso,sym`` reads it."""
    exe = shutil.which("perf")
    if exe is None:
        raise SystemExit("--perf: perf is not installed (apt install linux-perf)")
    os.makedirs(out_dir, exist_ok=True)
    return subprocess.Popen(
        [exe, "record", "-F", "999", "-p", str(pid), "-o", os.path.join(out_dir, "perf.data")],
        stdout=subprocess.DEVNULL,
        stderr=open(os.path.join(out_dir, "perf.log"), "w"),
    )


def finish_perf(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)  # perf writes its file and exits on SIGINT
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
