"""Benchmark: lockstep closed loop speed (1 kHz physics and eq. 16, 100 Hz eq. 5, 20 Hz planning).

Run: ``python benchmarks/bench_lockstep.py [--vehicles 2 8 32] [--sim-s S]``. For each formation
size the vehicles start on their circle (radius chosen so that ring neighbours are at least
1.5 m apart) and the run is timed end to end; the real-time factor is simulated seconds per
wall-clock second. A second table times the vectorised 1 kHz inner step alone.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from flightd.control.attitude import AttitudeGains
from flightd.planning.surround import PlannerParams
from sim.airframe import DEFAULT_AIRFRAME
from sim.batch import BatchAttitudeController, BatchDynamics
from sim.lockstep import LockstepConfig, run_lockstep

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from bench_planner import machine


def formation(n: int) -> tuple[PlannerParams, np.ndarray, np.ndarray]:
    r = max(1.5, 1.5 / (2.0 * math.sin(math.pi / n)))
    rate = min(0.3, 0.4 / r)  # keep the circling speed below the 0.5 m/s box
    prm = PlannerParams(target_distance_m=r, circling_rate_rad_s=rate)
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    start = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    return prm, start, ang + np.pi


def inner_step_us(n: int, steps: int = 3000) -> float:
    af = DEFAULT_AIRFRAME
    dyn = BatchDynamics(af, n)
    att = BatchAttitudeController(AttitudeGains(), af.inertia_kg_m2, n)
    x = dyn.x
    x[2] = 1.5
    x[6] = 1.0
    q_d = np.zeros((4, n))
    q_d[0] = 1.0
    att.set_reference(q_d)
    thrust = np.full(n, af.mass_kg * af.gravity_m_s2)
    t0 = time.perf_counter()
    for _ in range(steps):
        tau = att.torque(x[6:10], x[10:13])
        dyn.step(x, thrust, tau, 0.001)
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, nargs="+", default=[2, 8, 32])
    ap.add_argument("--sim-s", type=float, default=None, help="simulated seconds (default 20 / 10 / 4 s)")
    args = ap.parse_args()
    print(machine())
    head = ("vehicles", "sim s", "wall s", "x real time", "min sep m", "radius m")
    print(" ".join(f"{h:>{w}s}" for h, w in zip(head, (8, 6, 7, 11, 9, 8), strict=True)))
    for n in args.vehicles:
        prm, start, yaw = formation(n)
        sim_s = args.sim_s or (20.0 if n <= 2 else 10.0 if n <= 8 else 4.0)
        cfg = LockstepConfig(start_p_m=start, duration_s=sim_s, planner=prm, start_yaw_rad=yaw)
        t0 = time.perf_counter()
        res = run_lockstep(cfg)
        wall = time.perf_counter() - t0
        print(
            f"{n:8d} {sim_s:6.1f} {wall:7.2f} {sim_s / wall:11.1f} "
            f"{res.min_separation_m().min():9.2f} {prm.target_distance_m:8.2f}"
        )
    print("vectorised 1 kHz inner step (eq. 16 + RK4 eq. 1), all vehicles:")
    for n in args.vehicles:
        print(f"{n:8d} vehicles {inner_step_us(n):8.1f} us per step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
