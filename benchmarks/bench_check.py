"""Benchmark: ``flightd check`` as a whole process, and what the config costs at daemon start-up.

Run: ``python benchmarks/bench_check.py [--reps 5] [FILE ...]`` (default: the two example
vehicle files). Prints the machine, then for ``python -m flightd.cli check FILE...`` the median,
min and max wall time and the median CPU time of ``--reps`` runs and the largest peak RSS; then the same for
a process that only imports :mod:`flightd.config` and, for comparison, one that imports
pydantic v2 and validates one small model (the library the declarations could have used).
Results go to ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys

from _host import machine

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_FILES = ["configs/vehicle-sim-1.yaml", "configs/vehicle-sim-2.yaml"]

PYDANTIC = (
    "from pydantic import BaseModel, Field\n"
    "class A(BaseModel):\n"
    "    rate_hz: float = Field(100.0, ge=20, le=500)\n"
    "A(rate_hz=50)\n"
)


def run(argv: list[str], reps: int) -> tuple[list[float], list[float], float]:
    """Wall and CPU (user + system) seconds of each run of ``python ARGV``, and the largest peak
    RSS (MiB) among them. CPU time is the figure to compare on a loaded machine.

    Each run is timed inside a small wrapper process around it, so that the wrapper's own
    start-up is not counted and ``ru_maxrss`` of the wrapper's children is that run's alone."""
    times, cpu = [], []
    peak = 0.0
    for _ in range(reps):
        r = subprocess.run([sys.executable, "-c", _WRAP, *argv], cwd=REPO, capture_output=True, text=True)
        try:
            rc, elapsed, cpu_s, rss = r.stdout.split()
        except ValueError:
            raise SystemExit(f"{argv}: no measurement: {r.stderr[-500:]}") from None
        if int(rc) not in (0, 2):  # flightd check exits 2 on a problem: still a full run
            raise SystemExit(f"{argv} exited {rc}")
        times.append(float(elapsed))
        cpu.append(float(cpu_s))
        peak = max(peak, float(rss))
    return times, cpu, peak


# runs ``python ARGV`` and prints its exit status, wall seconds, CPU seconds and peak RSS in MiB
_WRAP = (
    "import resource, subprocess, sys, time\n"
    "t0 = time.perf_counter()\n"
    "quiet = {'stdout': subprocess.DEVNULL, 'stderr': subprocess.DEVNULL}\n"
    "r = subprocess.run([sys.executable, *sys.argv[1:]], **quiet)\n"
    "t = time.perf_counter() - t0\n"
    "u = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "print(r.returncode, t, u.ru_utime + u.ru_stime, u.ru_maxrss / 1024)\n"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("files", nargs="*", default=DEFAULT_FILES)
    args = ap.parse_args()
    print(machine())
    cases = [
        ("flightd check " + " ".join(args.files), ["-m", "flightd.cli", "check", *args.files]),
        ("import flightd.config", ["-c", "import flightd.config"]),
        ("pydantic v2: import + one model", ["-c", PYDANTIC]),
        ("python -c pass", ["-c", "pass"]),
    ]
    print("| case | wall median s | wall min s | wall max s | CPU median s | peak RSS MiB |")
    print("|---|---|---|---|---|---|")
    for name, argv in cases:
        times, cpu, peak = run(argv, args.reps)
        print(
            f"| {name} | {statistics.median(times):.3f} | {min(times):.3f} | {max(times):.3f} "
            f"| {statistics.median(cpu):.3f} | {peak:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
