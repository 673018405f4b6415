"""Benchmark: start-up of ``flightd run`` and of ``flightd check``, whole processes timed from
outside.

- ``flightd run``: the simulator (one PX4 vehicle) runs; the daemon process is started
  ``--reps`` times, each time timed from just before its spawn to the line saying its mission
  went ``connect -> wait_mocap`` (config loaded, Zenoh open, the autopilot connected and its
  first telemetry in). The log lines on the way give the split: the config loaded and logging
  set up (the first log line), Zenoh open and the flight log open (``flight log``), MAVSDK
  connecting (``connecting to``), connected (``wait_mocap``). Each daemon is then stopped with
  SIGTERM (it is on the ground: it exits at once).
- ``flightd check FILE...`` (default: the two example vehicle files), ``--reps`` times.
- for reference: ``python -c pass``, the interpreter alone.

Medians (and min / max) of the wall times, and for ``check`` and ``pass`` the median CPU time
(user + system, from ``os.wait4``), which load from other jobs inflates less than wall time.
Targets (issue #15): run -> wait_mocap < 1.5 s, check on two files < 0.5 s.

    python benchmarks/bench_startup.py [--reps 7] [--no-run] [--pyc DIR] [--out DIR] [FILE ...]

Python compiles every module it imports unless it finds the cached bytecode; an environment
with ``PYTHONDONTWRITEBYTECODE`` set (some CI and container images) never writes that cache, so
every start compiles flightd's modules again. ``--pyc DIR`` runs the children with the cache
on, kept under DIR (``PYTHONPYCACHEPREFIX``), as a deployed daemon runs (pip byte-compiles what
it installs); the first, warming run writes it. The script prints which case it measured.

It starts the simulator: run it under the full-stack lock, alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from _host import machine  # noqa: E402

DEFAULT_FILES = ["configs/vehicle-sim-1.yaml", "configs/vehicle-sim-2.yaml"]
#: (name, regex) of the daemon's log lines timed on the way to wait_mocap, in their order
MILESTONES = (
    ("first log line", r"."),
    ("flight log open", r"flight log "),
    ("MAVSDK connecting", r"connecting to "),
    ("wait_mocap", r"mission connect -> wait_mocap"),
)


#: the children's environment (``--pyc`` changes it)
ENV = dict(os.environ)


def timed(argv: list[str]) -> tuple[float, float, int]:
    """Run ``argv`` to its end: (wall s, CPU s user + system, exit status)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    return wall, ru.ru_utime + ru.ru_stime, p.returncode


def run_once(cfg_path: str, out_dir: str, k: int, timeout_s: float = 30.0) -> dict[str, float]:
    """Start one ``flightd run``; s from spawn to each milestone (NaN when not seen)."""
    log_path = os.path.join(out_dir, f"run{k}.log")
    env = dict(ENV, PYTHONUNBUFFERED="1")
    env.pop("NOTIFY_SOCKET", None)
    argv = [sys.executable, "-m", "flightd.cli", "run", "--config", cfg_path]
    seen: dict[str, float] = {}
    with open(log_path, "w") as logf:
        t0 = time.perf_counter()
        p = subprocess.Popen(
            argv, cwd=REPO, stdout=logf, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, env=env, text=True
        )
        deadline = t0 + timeout_s
        try:
            for line in p.stderr:
                t = time.perf_counter() - t0
                logf.write(line)
                for name, rx in MILESTONES:
                    if name not in seen and re.search(rx, line):
                        seen[name] = t
                if "wait_mocap" in seen or time.perf_counter() > deadline:
                    break
        finally:
            p.send_signal(signal.SIGTERM)
            try:
                rest, _ = p.communicate(timeout=20)
                logf.write(rest or "")
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
    return {name: seen.get(name, float("nan")) for name, _ in MILESTONES}


def stats(vals: list[float]) -> str:
    return f"{statistics.median(vals):.3f} ({min(vals):.3f}–{max(vals):.3f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="*", default=DEFAULT_FILES)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--no-run", action="store_true", help="only check and pass (no simulator)")
    ap.add_argument("--out", default=os.path.join(REPO, "runs", "bench-startup"))
    ap.add_argument("--pyc", metavar="DIR", help="bytecode cache on, under DIR (PYTHONPYCACHEPREFIX)")
    args = ap.parse_args(argv)
    if args.pyc:
        ENV.pop("PYTHONDONTWRITEBYTECODE", None)
        ENV["PYTHONPYCACHEPREFIX"] = os.path.abspath(args.pyc)
    cache = "off (PYTHONDONTWRITEBYTECODE)" if ENV.get("PYTHONDONTWRITEBYTECODE") else "on"
    if args.pyc:
        cache += f", under {ENV['PYTHONPYCACHEPREFIX']}"
    print(machine())
    print(f"bytecode cache: {cache}")
    results: dict = {"machine": machine(), "reps": args.reps, "bytecode_cache": cache}
    # warm the page cache once so every run below starts alike
    timed([sys.executable, "-m", "flightd.cli", "check", *args.files])

    rows = []
    if not args.no_run:
        from sim.scenario.stack import Stack

        out = os.path.join(args.out, time.strftime("%Y%m%dT%H%M%S", time.gmtime()))
        stack = Stack(out, [{"flavour": "px4", "start_enu_m": [1.0, 0.0, 0.0]}])
        runs = []
        try:
            stack.start(daemons=False)
            for k in range(args.reps):
                runs.append(run_once(stack.vehicle_yamls[0], out, k))
        finally:
            stack.close()
        results["run"] = runs
        for name, _ in MILESTONES:
            vals = [r[name] for r in runs if r[name] == r[name]]
            if vals:
                rows.append((f"`flightd run`: spawn → {name}", stats(vals), ""))

    pass_runs = [timed([sys.executable, "-c", "pass"]) for _ in range(args.reps)]
    check_runs = []
    for _ in range(args.reps):
        check_runs.append(timed([sys.executable, "-m", "flightd.cli", "check", *args.files]))
    if any(rc != 0 for _, _, rc in check_runs):
        print("warning: flightd check exited non-zero", file=sys.stderr)
    results["check"] = check_runs
    results["pass"] = pass_runs
    rows.append(
        (
            f"`flightd check` ({len(args.files)} files)",
            stats([w for w, _, _ in check_runs]),
            f"{statistics.median([c for _, c, _ in check_runs]):.3f}",
        )
    )
    rows.append(
        (
            "`python -c pass`",
            stats([w for w, _, _ in pass_runs]),
            f"{statistics.median([c for _, c, _ in pass_runs]):.3f}",
        )
    )
    print(f"\n{args.reps} runs each; load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("\n| case | wall median s (min–max) | CPU median s |")
    print("|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    if not args.no_run:
        with open(os.path.join(out, "startup.json"), "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
