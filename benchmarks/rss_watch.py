"""Watch every ``flightd run`` process's resident memory and snapshot the one that grows.

Runs in its own process next to a benchmark (``bench_daemon.py``, ``bench_mission.py``), one
thread. Every ``--period-s`` it reads each daemon's ``/proc/<pid>/status`` (VmRSS [kB], thread
count) and writes one JSON line per daemon to ``OUT/samples.jsonl``. It takes a snapshot of a
daemon (``/proc/<pid>/smaps``, ``status``, every thread's kernel name and, where py-spy is
installed, ``py-spy dump --native``) into ``OUT/<pid>-<reason>/``:

- ``baseline``: once per daemon, when its thread count first reaches ``--baseline-threads``;
- ``threadsN``: whenever a thread whose name is not in the daemon's first full list appears;
- ``rss``: once per daemon, when its VmRSS first crosses ``--threshold-mb``; only this one
  runs py-spy, because a dump stops the daemon.

Each snapshot's ``shm.json`` lists the ``/dev/shm`` files of a MiB or more that the daemon maps,
with every process that maps them too (so the one that made a shared-memory segment shows).

``OUT/events.jsonl`` lists the snapshots with their time. Usage::

    python benchmarks/rss_watch.py OUT --duration-s 150 [--threshold-mb 80]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import time


def daemon_pids() -> dict[int, str]:
    """Pids of ``flightd run`` processes -> their vehicle config's file name."""
    found = {}
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            with open(f"/proc/{p}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            continue
        if b"run" not in argv:
            continue
        cfgs = [a for a in argv if a.endswith(b".yaml")]
        if not any(b"flightd" in a for a in argv[:3]) or not cfgs:
            continue
        found[int(p)] = os.path.basename(cfgs[0].decode())
    return found


def status(pid: int) -> tuple[int, int]:
    """(VmRSS [kB], thread count) of ``pid``."""
    with open(f"/proc/{pid}/status") as f:
        text = f.read()
    rss = int(text.split("VmRSS:")[1].split()[0])
    threads = int(text.split("Threads:")[1].split()[0])
    return rss, threads


def thread_names(pid: int) -> dict[int, str]:
    names = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                names[int(tid)] = f.read().strip()
        except OSError:
            pass
    return names


def shm_sharers(pid: int, min_kb: int = 1024) -> dict[str, list[int]]:
    """Each ``/dev/shm`` file of at least ``min_kb`` that ``pid`` maps -> every pid mapping it."""
    files = set()
    with open(f"/proc/{pid}/maps") as f:
        for line in f:
            parts = line.split()
            if len(parts) >= 6 and parts[5].startswith("/dev/shm/"):
                lo, hi = (int(x, 16) for x in parts[0].split("-"))
                if (hi - lo) // 1024 >= min_kb:
                    files.add(parts[5])
    sharers: dict[str, list[int]] = {name: [] for name in files}
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            with open(f"/proc/{p}/maps") as f:
                text = f.read()
        except OSError:
            continue
        for name in files:
            if name in text:
                sharers[name].append(int(p))
    return sharers


def _cmd(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")[:200]
    except OSError:
        return ""


def snapshot(out: str, pid: int, reason: str, py_spy: bool) -> str:
    """Copy what says where ``pid``'s memory is into ``out/<pid>-<reason>/``; returns the dir.

    ``py_spy``: also ``py-spy dump`` it, which stops the process for a moment (long enough for
    the daemon's loop watchdog to trip while it flies)."""
    d = os.path.join(out, f"{pid}-{reason}")
    os.makedirs(d, exist_ok=True)
    for name in ("smaps", "status", "maps"):
        try:
            shutil.copyfile(f"/proc/{pid}/{name}", os.path.join(d, name))
        except OSError:
            pass
    with open(os.path.join(d, "threads.json"), "w") as f:
        json.dump(thread_names(pid), f, indent=1)
    try:
        sharers = {k: [(p, _cmd(p)) for p in v] for k, v in shm_sharers(pid).items()}
    except OSError:
        sharers = {}
    with open(os.path.join(d, "shm.json"), "w") as f:
        json.dump(sharers, f, indent=1)
    spy = shutil.which("py-spy")
    if spy and py_spy:
        with open(os.path.join(d, "py-spy.txt"), "w") as f:
            subprocess.run(
                [spy, "dump", "--pid", str(pid), "--native"], stdout=f, stderr=subprocess.STDOUT, timeout=20
            )
    return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--duration-s", type=float, default=150.0)
    ap.add_argument("--period-s", type=float, default=0.2)
    ap.add_argument("--threshold-mb", type=float, default=80.0)
    ap.add_argument("--baseline-threads", type=int, default=21)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    samples = open(os.path.join(args.out, "samples.jsonl"), "w")
    events = open(os.path.join(args.out, "events.jsonl"), "w")
    known: dict[int, set[str]] = {}
    crossed: set[int] = set()
    n_threads_events = 0
    t_end = time.time() + args.duration_s
    while time.time() < t_end:
        t = time.time()
        for pid, cfg in daemon_pids().items():
            try:
                rss_kb, n = status(pid)
                names = set(thread_names(pid).values())
            except (OSError, IndexError, ValueError):
                continue
            samples.write(
                json.dumps({"t": round(t, 2), "pid": pid, "cfg": cfg, "rss_kb": rss_kb, "threads": n})
            )
            samples.write("\n")
            reasons = []
            if pid not in known and n >= args.baseline_threads:
                known[pid] = names
                reasons.append("baseline")
            elif pid in known and names - known[pid]:
                n_threads_events += 1
                reasons.append(f"threads{n_threads_events}")
                new = sorted(names - known[pid])
                known[pid] |= names
            if pid not in crossed and rss_kb > args.threshold_mb * 1024:
                crossed.add(pid)
                reasons.append("rss")
            for r in reasons:
                d = snapshot(args.out, pid, r, py_spy=(r == "rss"))
                ev = {"t": round(t, 2), "pid": pid, "cfg": cfg, "reason": r, "rss_kb": rss_kb, "dir": d}
                if r.startswith("threads"):
                    ev["new_threads"] = new
                events.write(json.dumps(ev) + "\n")
                events.flush()
        samples.flush()
        time.sleep(max(0.0, args.period_s - (time.time() - t)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
