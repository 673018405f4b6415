"""Benchmark: one planning step (40 particles, 30 iterations, 3 peers), side by side with pyswarms.

Run: ``python benchmarks/bench_planner.py [--reps N]``. Prints the machine, then medians of
- the PSO kernel alone (flightd.planning.pso.SwarmSolver.minimize) on one step's cost,
- a whole SurroundPlanner.plan() call (validation + cost construction + PSO): the compiled step
  (one ``_pso_c.plan_step`` call) and the Python step around the compiled kernel,
- a plain vectorised numpy PSO (allocating, per-iteration random draws) on the same cost,
- pyswarms.single.GlobalBestPSO on the same cost, particle count and iteration budget,
interleaved in one run so that machine load hits all of them alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import statistics
import sys
import tempfile
import time

import _host
import numpy as np

from flightd.planning.pso import DistanceCost, SwarmSettings, SwarmSolver
from flightd.planning.surround import PlannerParams, SurroundPlanner


def machine() -> str:
    return _host.machine(f"numpy {np.__version__}")


def scenario(params: PlannerParams):
    """Vehicle 1 of 4 (3 peers) slightly off its slot around a static target."""
    own = (1.45, 0.08)
    peers = {2: (0.05, 1.52), 3: (-1.5, -0.02), 4: (0.02, -1.49)}
    return own, (0.0, 0.0), peers


def plain_numpy_pso(cost: DistanceCost, h_max: float, s: SwarmSettings, rng: np.random.Generator):
    """Textbook vectorised PSO: fresh arrays and random draws every iteration."""
    x = rng.uniform(-h_max, h_max, (s.particles, 2))
    v = rng.uniform(-h_max, h_max, (s.particles, 2)) * 0.5
    f = cost(x)
    pb, pbf = x.copy(), f.copy()
    g = pb[np.argmin(pbf)].copy()
    for _ in range(s.iterations):
        r1 = rng.random((s.particles, 2))
        r2 = rng.random((s.particles, 2))
        v = s.inertia * v + s.cognitive * r1 * (pb - x) + s.social * r2 * (g - x)
        x = np.clip(x + v, -h_max, h_max)
        f = cost(x)
        better = f < pbf
        pb[better] = x[better]
        pbf[better] = f[better]
        g = pb[np.argmin(pbf)].copy()
    return g, float(pbf.min())


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=300)
    args = ap.parse_args()
    logging.getLogger("pyswarms").setLevel(logging.ERROR)
    # pyswarms' reporter opens report.log in the working directory for every optimiser it
    # builds: keep that out of the caller's directory (removed when the benchmark ends)
    scratch = tempfile.TemporaryDirectory(prefix="bench_planner-")
    os.chdir(scratch.name)
    try:
        import pyswarms
        from pyswarms.single import GlobalBestPSO
    except ImportError:  # pragma: no cover
        print("pyswarms is not installed (pip install -e '.[bench]')", file=sys.stderr)
        return 2

    prm = PlannerParams()
    own, tgt, peers = scenario(prm)
    planner = SurroundPlanner(prm, 1)
    cost, info = planner.build_cost(own, tgt, peers)
    h_max = prm.h_max_m
    settings = SwarmSettings(prm.particles, prm.iterations, prm.inertia, prm.cognitive, prm.social)
    solver = SwarmSolver(settings, np.random.default_rng(0))
    solver_np = SwarmSolver(settings, np.random.default_rng(0), kernel="numpy")
    planner_np = SurroundPlanner(dataclasses.replace(prm, pso_kernel="numpy"), 1)
    # the Python step around the compiled kernel (the reference of the compiled step)
    planner_py = SurroundPlanner(prm, 1, step="python") if hasattr(planner, "step") else None
    seeds = [info["eta"]]
    rng_plain = np.random.default_rng(1)
    bounds = (np.array([-h_max, -h_max]), np.array([h_max, h_max]))
    options = {"c1": prm.cognitive, "c2": prm.social, "w": prm.inertia}

    def run_pyswarms():
        opt = GlobalBestPSO(n_particles=prm.particles, dimensions=2, options=options, bounds=bounds)
        return opt.optimize(cost, iters=prm.iterations, verbose=False)

    cases = {
        f"kernel ({solver.kernel}, SwarmSolver.minimize)": lambda: solver.minimize(cost, h_max, seeds),
        f"whole step ({getattr(planner, 'step', solver.kernel)}, SurroundPlanner.plan)": lambda: planner.plan(
            own, tgt, peers
        ),
        "kernel (numpy, SwarmSolver.minimize)": lambda: solver_np.minimize(cost, h_max, seeds),
        **(
            {f"whole step (Python step, {solver.kernel} kernel)": lambda: planner_py.plan(own, tgt, peers)}
            if planner_py is not None
            else {}
        ),
        "whole step (numpy, SurroundPlanner.plan)": lambda: planner_np.plan(own, tgt, peers),
        "plain vectorised numpy PSO": lambda: plain_numpy_pso(cost, h_max, settings, rng_plain),
        f"pyswarms {pyswarms.__version__} GlobalBestPSO": run_pyswarms,
    }
    for fn in cases.values():  # warm up
        for _ in range(5):
            fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(args.reps):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)

    print(machine())
    print(
        f"one planning step: {prm.particles} particles x {prm.iterations} iterations, "
        f"3 peers, {cost.rows} cost rows, {args.reps} repetitions interleaved"
    )
    ref = statistics.median(times[list(cases)[1]])
    print(f"{'case':44s} {'median ms':>10s} {'p90 ms':>8s} {'vs whole step':>13s}")
    for name, ts in times.items():
        med = statistics.median(ts)
        p90 = sorted(ts)[int(0.9 * len(ts))]
        print(f"{name:44s} {med * 1e3:10.3f} {p90 * 1e3:8.3f} {med / ref:12.1f}x")
    # solution quality on the same cost: best values found (lower is better)
    vals = {
        "kernel": solver.minimize(cost, h_max, seeds)[1],
        "pyswarms": float(run_pyswarms()[0]),
    }
    g = np.linspace(-h_max, h_max, 801)
    grid = float(cost.values(g[:, None] + 1j * g[None, :]).min())
    print(f"cost found: kernel {vals['kernel']:.6f}, pyswarms {vals['pyswarms']:.6f}, grid {grid:.6f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
