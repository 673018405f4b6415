"""Every scenario passes its criteria in lockstep on the default plant with realistic sensors,
for 2 and 4 vehicles.

The plant: PX4's own inner loop (``mc_att_control`` + ``mc_rate_control``), the mixer, lagging
motors and rotor drag on the ``default-1kg`` airframe; mocap with the ``realistic`` preset
(latency, noise, dropped frames). The daemon's own control step and planner fly it
(:mod:`sim.daemon_lockstep`). Pure: no processes, no network.

A scenario written for the other formation size gets its vehicles on a ring around the target
(ids counter-clockwise, so vehicle 2 stays vehicle 1's neighbour) and its pushes towards a
neighbour scaled by the ratio of the ring spacings (a 1.5 m push between two vehicles 3 m apart
leaves them as far apart as a 1.06 m push between four 2.12 m apart). The criteria are the
scenario's own, never changed.
"""

from __future__ import annotations

import copy
import math
import os

import pytest
import yaml

from sim.daemon_lockstep import run_mission
from sim.scenario.scenario import parse_scenario

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIOS = ("static-target", "moving-target", "disturbed-agent", "four-drones")


def _raw(name: str) -> dict:
    with open(os.path.join(REPO, "configs", f"{name}.yaml"), encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def _with_vehicles(raw: dict, n: int) -> dict:
    """``raw`` flown by ``n`` vehicles (unchanged when it already has n)."""
    raw = copy.deepcopy(raw)
    have = raw["vehicles"]
    if len(have) == n:
        return raw
    x0, y0 = have[0]["start_m"][:2]
    radius = math.hypot(x0, y0)
    theta0 = math.atan2(y0, x0)
    out = []
    for k in range(n):
        th = theta0 + 2.0 * math.pi * k / n
        x, y = radius * math.cos(th), radius * math.sin(th)
        out.append(
            {
                **{key: v for key, v in have[0].items() if key not in ("start_m", "yaw_deg")},
                "start_m": [round(x, 3), round(y, 3), 0.0],
                "yaw_deg": round(math.degrees(th + math.pi) % 360.0, 1),
            }
        )
    raw["vehicles"] = out
    r = raw["fleet"]["formation"]["target_distance_m"]
    scale = (2 * r * math.sin(math.pi / n)) / (2 * r * math.sin(math.pi / len(have)))
    for d in raw.get("disturbances") or []:
        if d.get("kind") == "push" and "distance_m" in d:
            d["distance_m"] = round(d["distance_m"] * scale, 3)
    return raw


def _realistic(raw: dict) -> dict:
    sim = raw.setdefault("sim", {})
    sim["vehicle_defaults"] = {"inner_loop": "own", "airframe": {"preset": "default-1kg"}}
    sim["mocap"] = {"preset": "realistic", **(sim.get("mocap") or {})}
    return raw


@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_passes_in_lockstep_on_the_realistic_plant(name, n):
    raw = _realistic(_with_vehicles(_raw(name), n))
    sc = parse_scenario(raw, f"{name}-{n}")
    assert len(sc.vehicles) == n
    res = run_mission(sc)
    m = res.metrics
    assert m["vehicles"] == n
    assert res.passed, (m["failures"], {k: m.get(k) for k in ("target_distance_rms_m", "min_separation_m")})
    # the realistic plant was flown: every vehicle's hover-thrust estimate is alive and sane
    for v in res.vehicles:
        assert v.failure == ""
        assert v.hover_thrust_norm is None or 0.2 < v.hover_thrust_norm < 0.9
