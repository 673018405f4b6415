"""Benchmark: lockstep closed loop speed (1 kHz physics and eq. 16, 100 Hz eq. 5, 20 Hz planning).

Run: ``python benchmarks/bench_lockstep.py [--vehicles 2 8 32] [--sim-s S]
[--inner-loops auto px4 ardupilot]``.
For each formation size and inner loop the vehicles start on their circle (radius chosen so
that ring neighbours are at least 1.5 m apart) and the run is timed end to end; the real-time
factor is simulated seconds per wall-clock second. Inner loops (``LockstepConfig.inner_loop``):
``auto`` is the paper's eq. 16 (compiled when built), ``px4`` / ``ardupilot`` PX4's /
ArduCopter's own inner loop with the mixer, lagging motors and rotor drag; each own loop's cost
is the share of eq. 16's speed it loses. A second table times the 1 kHz inner step alone.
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
from sim.batch import (
    COMPILED_INNER,
    BatchAttitudeController,
    BatchDynamics,
    CompiledArduPilotPlant,
    CompiledInnerLoop,
    CompiledPx4Plant,
)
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


def compiled_step_us(n: int, inner: str, steps: int = 3000) -> float:
    """One physics step of all vehicles in the compiled loop ('eq16', 'px4' or 'ardupilot'), hovering."""
    af = DEFAULT_AIRFRAME
    own = inner != "eq16"
    if inner == "px4":
        loop = CompiledPx4Plant(af, n)
    elif inner == "ardupilot":
        loop = CompiledArduPilotPlant(af, n)
    else:
        loop = CompiledInnerLoop(AttitudeGains(), af, n)
    x = loop.x if own else loop.xs
    x[:, 2] = 1.5
    x[:, 6] = 1.0
    thrust = np.full(n, af.hover_thrust_norm if own else af.mass_kg * af.gravity_m_s2)
    t0 = time.perf_counter()
    loop.run(thrust, steps, 0.001)
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, nargs="+", default=[2, 8, 32])
    ap.add_argument("--sim-s", type=float, default=None, help="simulated seconds (default 20 / 10 / 4 s)")
    ap.add_argument(
        "--inner-loops",
        nargs="+",
        default=["auto", "px4", "ardupilot"],
        help="LockstepConfig.inner_loop values",
    )
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs per case, interleaved; the fastest is reported"
    )
    args = ap.parse_args()
    print(machine())
    head = ("vehicles", "inner", "sim s", "wall s", "x real time", "min sep m", "radius m")
    print(" ".join(f"{h:>{w}s}" for h, w in zip(head, (8, 9, 6, 7, 11, 9, 8), strict=True)))
    speed: dict[tuple[int, str], float] = {}
    for n in args.vehicles:
        prm, start, yaw = formation(n)
        sim_s = args.sim_s or (20.0 if n <= 2 else 10.0 if n <= 8 else 4.0)
        walls: dict[str, float] = {}
        min_sep: dict[str, float] = {}
        for _ in range(max(1, args.repeat)):
            for il in args.inner_loops:  # interleaved per size, so that load hits all alike
                cfg = LockstepConfig(
                    start_p_m=start, duration_s=sim_s, planner=prm, start_yaw_rad=yaw, inner_loop=il
                )
                t0 = time.perf_counter()
                res = run_lockstep(cfg)
                walls[il] = min(walls.get(il, math.inf), time.perf_counter() - t0)
                min_sep[il] = float(res.min_separation_m().min())
        for il in args.inner_loops:
            wall = walls[il]
            speed[n, il] = sim_s / wall
            print(
                f"{n:8d} {il:>9s} {sim_s:6.1f} {wall:7.2f} {sim_s / wall:11.1f} "
                f"{min_sep[il]:9.2f} {prm.target_distance_m:8.2f}"
            )
    if "auto" in args.inner_loops:
        for (n, il), x in speed.items():
            if il in ("px4", "ardupilot"):
                cost = 1.0 - x / speed[n, "auto"]
                print(f"{n:8d} vehicles: {il} costs {100.0 * cost:5.1f} % of eq. 16's speed (target <= 30 %)")
    print("1 kHz inner step of all vehicles (inner loop + RK4 eq. 1):")
    for n in args.vehicles:
        line = f"{n:8d} vehicles {inner_step_us(n):8.1f} us per step (NumPy eq. 16)"
        if COMPILED_INNER:
            eq16, px4, ap = (compiled_step_us(n, k) for k in ("eq16", "px4", "ardupilot"))
            line += f", {eq16:6.2f} (compiled eq. 16), {px4:6.2f} (compiled PX4)"
            line += f", {ap:6.2f} (compiled ArduPilot)"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
