"""Benchmark: the CPU cost of the flight log's Foxglove records (``/tf``, ``/reference``, ``/scene``).

1. Micro-benchmark: building and writing each record through a real :class:`FlightLog` (the
   caller's encoding and the writer thread's MCAP work, both counted as process CPU time), times
   the rate the daemon records it at (``state.publish_rate_hz`` decimated by
   ``flightd.vehicle.outputs``), in % of one core. A scene holds the target and 3 peers.
2. ``--daemon``: ``bench_daemon.py`` (real simulator and daemons) run in pairs, with the records
   and without them (a ``sitecustomize`` on ``PYTHONPATH`` turns ``StatePublisher.record_pose``
   and ``record_scene`` into no-ops in the daemons), and the daemons' CPU in % of one core.

    python benchmarks/bench_flightlog_foxglove.py [--n 5000] [--daemon] [--pairs 1]
        [--vehicles 2] [--track-s 30]

Target (issue #14): the additions cost under 1 % of one core. Results: ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import numpy as np  # noqa: E402

from flightd.config_keys import KEYS  # noqa: E402
from flightd.io import foxglove_schemas as fx  # noqa: E402
from flightd.io.flightlog import FlightLog  # noqa: E402
from flightd.vehicle import outputs  # noqa: E402
from flightd.vehicle.state import PeerInfo  # noqa: E402

_NO_FOXGLOVE = """\
import flightd.vehicle.outputs as _o
_o.StatePublisher.record_pose = lambda self, msg: None
_o.StatePublisher.record_scene = lambda self, now, lifetime_s: None
"""


def _state_rate_hz() -> float:
    for k in KEYS:
        if k.path == "state.publish_rate_hz":
            return float(k.default)
    raise SystemExit("state.publish_rate_hz not declared")


def micro(n: int) -> dict:
    rate = _state_rate_hz()
    pose_hz = rate / max(1, round(rate / outputs.FOXGLOVE_POSE_HZ))
    scene_hz = rate / max(1, round(rate / outputs.FOXGLOVE_SCENE_HZ))
    p = np.array([1.2, -0.4, 1.5])
    q = np.array([0.98, 0.01, -0.02, 0.2])
    peers = {v: PeerInfo(v, np.array([float(v), 1.0, 1.5]), True, "track") for v in (2, 3, 4)}
    active = {v: i.position_m for v, i in peers.items()}

    def tf(t):
        return "/tf", fx.frame_transform(t, fx.WORLD_FRAME, "uav1", p, q)

    def ref(t):
        return "/reference", fx.pose_in_frame(t, fx.WORLD_FRAME, p, fx.yaw_quat(0.3))

    def scene(t):
        return "/scene", outputs.seen_scene(t, p, False, peers, active, {}, 1.2)

    res = {}
    with tempfile.TemporaryDirectory() as d:
        for name, make, hz in (("tf", tf, pose_hz), ("reference", ref, pose_hz), ("scene", scene, scene_hz)):
            fl = FlightLog(os.path.join(d, f"{name}.mcap"), queue_size=n + 10)
            c0 = time.process_time()
            for _ in range(n):
                t = time.time_ns()
                topic, rec = make(t)
                fl.log(topic, t, rec)
            fl.close()
            cpu_us = 1e6 * (time.process_time() - c0) / n
            res[name] = {
                "us_per_record": round(cpu_us, 1),
                "rate_hz": round(hz, 2),
                "core_pct": round(cpu_us * hz * 1e-4, 3),
            }
    res["total_core_pct"] = round(sum(v["core_pct"] for v in res.values()), 3)
    return res


def daemon_cpu(with_records: bool, vehicles: int, track_s: float, out: str) -> dict:
    env = dict(os.environ)
    if not with_records:
        site = tempfile.mkdtemp(prefix="no-foxglove-")
        with open(os.path.join(site, "sitecustomize.py"), "w") as f:
            f.write(_NO_FOXGLOVE)
        env["PYTHONPATH"] = os.pathsep.join([site, REPO, env.get("PYTHONPATH", "")])
    else:
        env["PYTHONPATH"] = os.pathsep.join([REPO, env.get("PYTHONPATH", "")])
    o = os.path.join(out, "with" if with_records else "without")
    subprocess.run(
        [
            sys.executable,
            os.path.join(REPO, "benchmarks", "bench_daemon.py"),
            "--vehicles",
            str(vehicles),
            "--track-s",
            str(track_s),
            "--out",
            o,
        ],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    bench_json = sorted(glob.glob(os.path.join(o, "*", "bench.json")))[-1]
    with open(bench_json, encoding="utf-8") as f:
        summary = json.load(f)
    cpus = [r["cpu_pct"] for r in summary["per_daemon"].values()]
    logs = glob.glob(os.path.join(os.path.dirname(bench_json), "**", "*.mcap"), recursive=True)
    return {
        "cpu_pct_per_daemon": cpus,
        "mean_cpu_pct": round(sum(cpus) / len(cpus), 2),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "flight_logs": len(logs),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=5000, help="records per topic in the micro-benchmark")
    ap.add_argument("--daemon", action="store_true", help="also measure real daemons with and without")
    ap.add_argument("--pairs", type=int, default=1)
    ap.add_argument("--vehicles", type=int, default=2)
    ap.add_argument("--track-s", type=float, default=30.0)
    ap.add_argument("--out", default=os.path.join(REPO, "runs", "bench-flightlog-foxglove"))
    args = ap.parse_args()
    res = {"micro": micro(args.n), "load_avg_1m": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}
    if args.daemon:
        runs = []
        for _ in range(args.pairs):
            for with_records in (True, False):
                r = daemon_cpu(with_records, args.vehicles, args.track_s, args.out)
                runs.append({"with_foxglove_records": with_records, **r})
        res["daemon"] = runs
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
