"""CPU per control tick, in process: the daemon's own tick over a replayed mocap stream.

Builds a real :class:`~flightd.vehicle.control_loop.ControlLoop` (tracks, mocap fault
detectors, safety verdict, :class:`~flightd.vehicle.control_step.ControlStep`) from an offline
vehicle config, with the real gate open on a link that drops the setpoint, and feeds it own and
target samples as CDR payloads (``flightd.io.cdr``) in Zenoh's sample shape: the vehicle
circles the target with millimetre noise, the target walks, a fresh plan every fifth tick; the
stamps are the monotonic clock's. Each tick runs ``ControlLoop._tick`` (decode, tracks,
health, safety, step; no MAVSDK call) and its thread CPU time is recorded.

Modes: ``warm`` (ticks back to back), ``touch`` (reads and writes ``--touch-mb`` MB between
ticks, evicting the caches as the other threads and processes do), ``sleep`` (sleeps 10 ms
between ticks, as the daemon does), ``nap`` (sleeps 1 ms) and ``spin`` (busy-waits 10 ms on the
clock, never sleeping). ``spin`` and ``nap`` against ``sleep`` tell how much of the cost after a
sleep is the length of the idle gap itself, not the work between ticks. ``--all`` runs every
mode in child processes for ``--rounds`` rounds and prints the median of the per-run medians::

    python benchmarks/bench_tick.py --all
    python benchmarks/bench_tick.py --ticks 3000 --mode warm --json
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

MODES = ("warm", "touch", "sleep", "nap", "spin")


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    """What the mocap slot reads of a ``zenoh.Sample``."""

    def __init__(self, data: bytes):
        self.payload = _Payload(data)


class _Link:
    """The gate's autopilot link, dropping every setpoint (the MAVSDK call is not measured)."""

    setpoint_errors = 0

    def send_attitude(self, roll_deg, pitch_deg, yaw_deg, thrust_norm) -> None:
        pass


def make_loop(workdir: Path):
    """A control loop in phase ``track``, its gate open; returns ``(loop, own, target)``."""
    from flightd.vehicle.control_step import TRACK
    from flightd.vehicle.gate import Gate
    from tests.helpers import offline_control_loop, offline_vehicle_config

    cfg = offline_vehicle_config(workdir / "v.yaml", {"log": {"flight_log": False}})
    stop = threading.Event()
    gate = Gate(
        cfg, link=_Link(), link_up=threading.Event(), stop_event=stop, on_trip=lambda r: None, log_event=print
    )
    loop, own, target = offline_control_loop(cfg, gate, stop, on_death=print)
    loop.step.begin(TRACK, 0.0, (1.5, 0.0, cfg.formation.altitude_m), 0.0, 0.0)
    gate.start()
    return loop, own, target


def samples(t: float, rng):
    """``(own payload, target payload, plan p_d, plan v_d)`` at capture time ``t`` (s): own
    circling the target at 1.5 m and 0.45 m/s, noise 1 mm; the target walks."""
    from flightd.geometry import quaternion as quat
    from flightd.io.cdr import Pose, encode_pose_stamped

    tx, ty = 0.2 * math.sin(0.1 * t), 0.2 * math.cos(0.07 * t)
    a = 0.3 * t
    x, y, z = tx + 1.5 * math.cos(a), ty + 1.5 * math.sin(a), 1.0
    nx, ny, nz = rng.normal(0.0, 0.001, 3)
    q = quat.from_euler_zyx(0.02 * math.sin(t), 0.02 * math.cos(t), a + math.pi)
    own = encode_pose_stamped(Pose(t, "world", (x + nx, y + ny, z + nz), q))
    tgt = encode_pose_stamped(Pose(t, "world", (tx, ty, 0.5), (1.0, 0.0, 0.0, 0.0)))
    p_d = np.array([tx + 1.5 * math.cos(a + 0.01), ty + 1.5 * math.sin(a + 0.01), 1.0])
    v_d = np.array([-0.45 * math.sin(a), 0.45 * math.cos(a), 0.0])
    return own, tgt, p_d, v_d


def run(mode: str, ticks: int, touch_mb: float) -> dict:
    """Per-tick thread CPU of ``ticks`` ticks in ``mode`` (after 200 to settle). The samples
    carry the monotonic clock's time as their stamps, 2 ms before the tick (the slot stamps
    their arrival with the same clock)."""
    from flightd.vehicle.control_step import Plan

    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as d:
        loop, own, target = make_loop(Path(d))
        junk = np.zeros(int(touch_mb * (1 << 20)) // 8)
        per_tick_ns = []
        tcpu = time.thread_time_ns
        for i in range(ticks + 200):
            if mode == "touch":
                junk += 1.0
            elif mode == "sleep":
                time.sleep(0.01)
            elif mode == "nap":
                time.sleep(0.001)
            elif mode == "spin":
                until = time.monotonic() + 0.01
                while time.monotonic() < until:
                    pass
            t = time.monotonic() - 0.002
            own_b, tgt_b, p_d, v_d = samples(t, rng)
            if i % 5 == 0:
                loop._plan = Plan(p_d, v_d, 0.0, t)
            own.slot.on_sample(_Sample(own_b))
            target.slot.on_sample(_Sample(tgt_b))
            now = time.monotonic()
            c0 = tcpu()
            loop._tick(now)
            c1 = tcpu()
            if i >= 200:  # the filters settled
                per_tick_ns.append(c1 - c0)
        assert loop.last_setpoint is not None and loop.last_setpoint.finite(), "the tick made no setpoint"
        assert not loop._gate.tripped, loop._gate.failsafe_reason
        us = np.array(per_tick_ns) / 1e3
        return {
            "mode": mode,
            "ticks": len(us),
            "median_us": round(float(np.median(us)), 1),
            "mean_us": round(float(us.mean()), 1),
            "p90_us": round(float(np.percentile(us, 90)), 1),
            "p99_us": round(float(np.percentile(us, 99)), 1),
        }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=MODES, default="warm")
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--touch-mb", type=float, default=8.0, help="memory touched between ticks (mode touch)")
    ap.add_argument("--all", action="store_true", help="every mode, each in child processes")
    ap.add_argument("--rounds", type=int, default=3, help="with --all: runs of each mode")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if not a.all:
        r = run(a.mode, a.ticks, a.touch_mb)
        print(json.dumps(r) if a.json else r)
        return 0
    runs: dict[str, list[dict]] = {}
    for _ in range(a.rounds):
        for mode in MODES:
            ticks = min(a.ticks, 1000) if mode in ("sleep", "spin") else a.ticks
            cmd = [sys.executable, __file__, "--mode", mode, "--ticks", str(ticks), "--json"]
            cmd += ["--touch-mb", str(a.touch_mb)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            runs.setdefault(mode, []).append(json.loads(out.strip().splitlines()[-1]))
    rows = []
    print(f"{'mode':6} {'runs':>4} {'median µs':>10} {'mean µs':>8} {'p90 µs':>7} {'p99 µs':>7}")
    for mode, rs in runs.items():
        med = {k: float(np.median([r[k] for r in rs])) for k in ("median_us", "mean_us", "p90_us", "p99_us")}
        rows.append({"mode": mode, "runs": len(rs), **med})
        print(
            f"{mode:6} {len(rs):4d} {med['median_us']:10.1f} "
            f"{med['mean_us']:8.1f} {med['p90_us']:7.1f} {med['p99_us']:7.1f}"
        )
    if a.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
