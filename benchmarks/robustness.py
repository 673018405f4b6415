"""The robustness table: scenarios × plant variants, each cell pass/fail by the scenario's criteria.

    python benchmarks/robustness.py                     # the whole grid in lockstep
    python benchmarks/robustness.py --scenarios static-target --variants nominal,mass+25%
    python benchmarks/robustness.py --full-stack "hover -15%"   # one row, full stack (flightd sim)

Lockstep (:mod:`sim.daemon_lockstep`): flightd's own control step (eq. 5, the attitude reference,
the thrust map with the hover-thrust estimate) and planner step against the simulated vehicle
with PX4's own inner loop, motors and drag (``inner_loop: own``), mocap with latency and noise,
in one process, as fast as the CPU allows. Full stack: the same scenario file through
``flightd sim`` (simulator and daemons as processes, MAVLink, Zenoh), one row of variants, so the
two can be compared. Results: benchmarks/RESULTS.md; envelope: docs/robustness.md.

Plant variants (on top of the realistic base plant below):

- ``nominal``: PX4 inner loop, ``default-1kg`` airframe, mocap 10 ms latency, 1 mm noise;
- ``mass+25%``: the airframe 25 % heavier than the daemon was told (its hover thrust too);
- ``hover -15%`` / ``hover +15%``: the daemon's ``vehicle.hover_thrust_norm`` 15 % below / above
  the truth (lockstep: set in the daemon's config; full stack: the airframe's ``thrust_scale``);
- ``motor lag 60ms``: motor time constant 60 ms;
- ``mocap latency 30ms``; ``mocap noise 5mm`` (1σ per axis);
- ``gusts 2m/s``: horizontal gusts of the force 2 m/s of wind make through the airframe's rotor
  drag, turning by 90° every 4 s from t = 10 s on;
- ``paper plant``: the paper's eq. 16 inner loop, instant thrust, no drag;
- ``micro-250g``, ``quad-2.5kg``: the other airframe presets (the daemon configured with their
  mass, max thrust and nominal hover thrust, as an integrator would calibrate them).

Run it under the full-stack lock: it is CPU heavy (``flock /tmp/flightd-fullstack.lock python
benchmarks/robustness.py``).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from sim.airframe import PRESETS  # noqa: E402
from sim.daemon_lockstep import run_mission  # noqa: E402
from sim.scenario.scenario import parse_scenario  # noqa: E402

SCENARIOS = ("static-target", "moving-target", "disturbed-agent", "four-drones")
BASE_PRESET = "default-1kg"
BASE_MOCAP = {"latency_s": 0.010, "position_noise_std_m": 0.001}
#: rotor drag per kg the gust force is derived from when the airframe has none, N/(m/s)/kg
GUST_DRAG_PER_KG = 0.3
GUST_WIND_M_S = 2.0
#: a cell that uses this share of any criterion's limit is listed with its closest criterion
NEAR_FRACTION = 0.7


def _variant(name: str) -> dict:
    """``{"airframe": {...}, "mocap": {...}, "inner_loop": ..., "hover_scale": x, "gusts": bool,
    "preset": ...}`` for variant ``name``."""
    v = {
        "airframe": {},
        "mocap": {},
        "inner_loop": "own",
        "hover_scale": 1.0,
        "gusts": False,
        "preset": BASE_PRESET,
    }
    if name == "nominal":
        pass
    elif name == "mass+25%":
        v["airframe"]["mass_kg"] = PRESETS[BASE_PRESET].mass_kg * 1.25
    elif name == "hover -15%":
        v["hover_scale"] = 0.85
    elif name == "hover +15%":
        v["hover_scale"] = 1.15
    elif name == "motor lag 60ms":
        v["airframe"]["motor_time_constant_s"] = 0.06
    elif name == "mocap latency 30ms":
        v["mocap"]["latency_s"] = 0.030
    elif name == "mocap noise 5mm":
        v["mocap"]["position_noise_std_m"] = 0.005
    elif name == "gusts 2m/s":
        v["gusts"] = True
    elif name == "paper plant":
        v["inner_loop"] = "paper"
        v["preset"] = "paper"
    elif name in ("micro-250g", "quad-2.5kg"):
        v["preset"] = name
    else:
        raise ValueError(f"unknown variant {name!r}")
    return v


VARIANTS = (
    "nominal",
    "mass+25%",
    "hover -15%",
    "hover +15%",
    "motor lag 60ms",
    "mocap latency 30ms",
    "mocap noise 5mm",
    "gusts 2m/s",
    "paper plant",
    "micro-250g",
    "quad-2.5kg",
)


def _gusts(af, duration_s: float) -> list[dict]:
    drag = float(af.rotor_drag_n_s_m[0]) or GUST_DRAG_PER_KG * af.mass_kg
    f = drag * GUST_WIND_M_S
    out = []
    t, k = 10.0, 0
    dirs = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))
    while t < duration_s:
        dx, dy = dirs[k % 4]
        out.append({"kind": "gust", "t_start_s": t, "duration_s": 4.0, "force_n": [f * dx, f * dy, 0.0]})
        t += 4.0
        k += 1
    return out


def scenario_for(name: str, variant: str, full_stack: bool = False):
    """The scenario ``name`` with the plant of ``variant``; returns (raw dict, daemon overrides)."""
    path = os.path.join(REPO, "configs", f"{name}.yaml")
    with open(path, encoding="utf-8") as fh:
        raw = yaml.safe_load(fh)
    v = _variant(variant)
    preset = v["preset"]
    af_base = PRESETS[preset]
    airframe = {"preset": preset, **v["airframe"]}
    over: dict = {}
    if v["preset"] != BASE_PRESET and v["preset"] != "paper":
        # calibrated for the airframe it flies: mass, max thrust, nominal hover thrust
        over.update(
            mass_kg=af_base.mass_kg,
            max_thrust_n=af_base.max_thrust_n,
            hover_thrust_norm=round(af_base.hover_thrust_norm, 4),
        )
    if v["hover_scale"] != 1.0:
        if full_stack:
            airframe["thrust_scale"] = v["hover_scale"]  # true hover = configured / scale
        else:
            over["hover_thrust_norm"] = round(af_base.hover_thrust_norm * v["hover_scale"], 4)
    sim = raw.setdefault("sim", {})
    sim["vehicle_defaults"] = {"inner_loop": v["inner_loop"], "airframe": airframe}
    sim["mocap"] = {**BASE_MOCAP, **sim.get("mocap", {}), **v["mocap"]}
    if v["gusts"]:
        af = PRESETS[preset]
        raw["disturbances"] = list(raw.get("disturbances") or []) + _gusts(af, 200.0)
    return raw, over


def run_cell(name: str, variant: str, duration_s: float | None = None) -> dict:
    """One lockstep cell; ``duration_s``: time in formation (None: the scenario's)."""
    raw, over = scenario_for(name, variant)
    sc = parse_scenario(copy.deepcopy(raw), f"{name}/{variant}")
    t0 = time.perf_counter()
    res = run_mission(sc, daemon_overrides=over or None, duration_s=duration_s)
    m = res.metrics
    return {
        "scenario": name,
        "variant": variant,
        "passed": bool(m["passed"]),
        **{k: m.get(k) for k in _METRICS},
        "failures": m["failures"],
        "hover_estimates": [v.hover_thrust_norm for v in res.vehicles],
        "wall_s": time.perf_counter() - t0,
    }


#: what a cell keeps of the scenario's metrics (sim/scenario/metrics.py)
_METRICS = (
    "target_distance_rms_m",
    "min_separation_m",
    "settle_time_s",
    "circling_rate_rad_s",
    "circling_rate_cmd_rad_s",
    "spacing_error_max_deg",
    "max_heading_error_deg",
    "altitude_error_max_m",
    "criteria",
)


def closest_criterion(c: dict) -> tuple[str, float] | None:
    """The criterion a cell came closest to (or went furthest past): ``(text, used)`` with
    ``used`` the share of the limit taken (> 1: failed), or None without metrics. Upper limits:
    value / limit; the safety distance: safety distance / min separation. The spacing criterion
    counts only where it is tighter than the settle tolerance (the metrics are taken from the
    sample after which the formation stays settled)."""
    k = c.get("criteria")
    if not k or c.get("target_distance_rms_m") is None:
        return None
    out = []

    def upper(name, key, limit_key, unit):
        v, lim = c.get(key), k.get(limit_key)
        if v is not None and lim:
            out.append((f"{name} {v:.3g} {unit} of {lim:g}", v / lim))

    upper("target-distance RMS", "target_distance_rms_m", "target_distance_rms_max_m", "m")
    if (k.get("spacing_tol_deg") or 0.0) < (k.get("settle_spacing_tol_deg") or 0.0):
        # otherwise settling (spacing within its tolerance from then on) already implies it
        upper("spacing error", "spacing_error_max_deg", "spacing_tol_deg", "deg")
    upper("heading error", "max_heading_error_deg", "heading_error_max_deg", "deg")
    upper("settle time", "settle_time_s", "max_settle_time_s", "s")
    upper("altitude error", "altitude_error_max_m", "altitude_error_max_m", "m")
    tol, cmd, rate = (
        k.get("circling_rate_tol_frac"),
        c.get("circling_rate_cmd_rad_s"),
        c.get("circling_rate_rad_s"),
    )
    if tol and cmd and rate is not None:
        out.append((f"circling rate {rate:.3f} rad/s vs {cmd:g}", abs(rate - cmd) / (tol * abs(cmd))))
    sep, safe = c.get("min_separation_m"), k.get("safety_distance_m")
    if sep and safe:
        out.append((f"min separation {sep:.2f} m vs safety distance {safe:g}", safe / sep))
    return max(out, key=lambda t: t[1]) if out else None


def _f(x, fmt="{:.3f}"):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def table(cells: list[dict], scenarios, variants) -> str:
    """Markdown: one row per variant, one column per scenario: pass/FAIL, RMS / min sep /
    settle / circling rate."""
    by = {(c["scenario"], c["variant"]): c for c in cells}
    head = "| plant variant | " + " | ".join(scenarios) + " |"
    lines = [head, "|---|" + "---|" * len(scenarios)]
    for v in variants:
        row = [v]
        for s in scenarios:
            c = by.get((s, v))
            if c is None:
                row.append("")
                continue
            mark = "pass" if c["passed"] else "**FAIL**"
            row.append(
                f"{mark} {_f(c['target_distance_rms_m'])} / {_f(c['min_separation_m'], '{:.2f}')} / "
                f"{_f(c['settle_time_s'], '{:.1f}')} / {_f(c['circling_rate_rad_s'])}"
            )
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines.append(
        "Cell: verdict, target-distance RMS [m] / min separation [m] / settle time [s] / "
        "circling rate [rad/s]."
    )
    fails = [c for c in cells if not c["passed"]]
    for c in fails:
        lines.append(f"- {c['scenario']} × {c['variant']}: " + "; ".join(c["failures"]))
    near = [(c, closest_criterion(c)) for c in cells]
    near = [(c, m) for c, m in near if m is not None and m[1] >= NEAR_FRACTION]
    if near:
        lines.append("")
        lines.append(f"Closest criterion where a cell used {100 * NEAR_FRACTION:.0f} % of a limit or more:")
        for c, (text, used) in near:
            lines.append(f"- {c['scenario']} × {c['variant']}: {text} ({100 * used:.0f} %)")
    return "\n".join(lines)


#: ``flightd`` as its console script runs it, from this interpreter (the package has no __main__)
_FLIGHTD_CLI = "import sys; from flightd.cli import main; sys.exit(main())"


def run_full_stack_row(variant: str, scenarios, out_root: str) -> list[dict]:
    cells = []
    for name in scenarios:
        raw, over = scenario_for(name, variant, full_stack=True)
        if over:
            print(f"note: full stack cannot set {sorted(over)} in the daemon config (the runner writes them)")
        with tempfile.TemporaryDirectory(prefix="flightd-robust-") as tmp:
            path = os.path.join(tmp, f"{name}.yaml")
            with open(path, "w", encoding="utf-8") as fh:
                yaml.safe_dump(raw, fh)
            out = os.path.join(out_root, f"{name}-{variant.replace(' ', '_').replace('%', 'pc')}")
            t0 = time.perf_counter()
            rc = subprocess.call([sys.executable, "-c", _FLIGHTD_CLI, "sim", path, "--out", out], cwd=REPO)
            try:
                with open(os.path.join(out, "metrics.json"), encoding="utf-8") as fh:
                    m = json.load(fh)
            except (OSError, ValueError) as exc:
                m = dict.fromkeys(_METRICS)
                m["passed"] = False
                m["failures"] = [f"flightd sim exited {rc} without metrics ({exc})"]
        cells.append(
            {
                "scenario": name,
                "variant": variant,
                "passed": rc == 0 and bool(m["passed"]),
                **{k: m.get(k) for k in _METRICS},
                "failures": m.get("failures", []),
                "wall_s": time.perf_counter() - t0,
            }
        )
    return cells


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--full-stack", metavar="ROW", help="fly this variant full stack instead")
    ap.add_argument("--duration", type=float, help="lockstep: seconds in formation (default: the scenario's)")
    ap.add_argument("--json", help="write the cells here")
    ap.add_argument("--out", default="/tmp/flightd-robustness", help="full stack: run folders")
    a = ap.parse_args(argv)
    scenarios = [s for s in a.scenarios.split(",") if s]
    if a.full_stack:
        variants = [a.full_stack]
        cells = run_full_stack_row(a.full_stack, scenarios, a.out)
    else:
        variants = [v for v in a.variants.split(",") if v]
        cells = []
        for v in variants:
            for s in scenarios:
                c = run_cell(s, v, a.duration)
                print(
                    f"{s:16s} {v:20s} {'pass' if c['passed'] else 'FAIL'} {c['wall_s']:.1f} s "
                    f"{c['failures']}",
                    flush=True,
                )
                cells.append(c)
    load = os.getloadavg()
    print()
    print(
        f"{time.strftime('%Y-%m-%d')}, {platform.node() and 'this machine'}: {os.cpu_count()} cores, "
        f"load {load[0]:.1f}, {'full stack' if a.full_stack else 'lockstep'}, "
        f"total {sum(c['wall_s'] for c in cells):.0f} s"
    )
    print(table(cells, scenarios, variants))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(cells, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
