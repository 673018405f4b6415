"""Scenario files for ``flightd sim``: what to fly, and the thresholds a run must meet. Parsed on
the main thread before anything starts.

A scenario is one YAML document::

    name: static-target
    duration_s: 60          # time in formation (after every vehicle reached `track`) before landing
    vehicles:               # one entry per drone; sysid = position in the list + 1
      - {autopilot: px4, start_m: [-2.5, 0.0, 0.0], yaw_deg: 0}
        # also: estimate (vision, the default: the autopilot fuses the forwarded mocap; or
        # truth), params (autopilot parameters by name)
    fleet: {...}            # flightd settings shared by every vehicle (the fleet file; see docs/daemon.md)
    target: {...}           # the ground vehicle (sim.target.target_from_config)
    disturbances: [...]     # pushes and gusts (sim.disturbances.disturbances_from_config)
    sim: {...}              # other simulator settings (physics_hz, mocap, seed; see docs/simulator.md)
    criteria: {...}         # sim.scenario.metrics.Criteria fields

The runner turns it into a simulator config and one flightd config per vehicle; both are
validated by their own loaders, so a bad key inside ``fleet`` or ``sim`` is reported by them with
its key path. ``target`` and ``disturbances`` are checked here, by the simulator's own builders,
so that their errors name the scenario file and the key path inside it.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
from dataclasses import dataclass, field, fields
from typing import Any

import yaml

from flightd.errors import ConfigError
from sim.scenario.metrics import Criteria

#: the mocap preset of a mission whose ``sim.mocap`` names none (sim.config MOCAP_PRESETS)
MISSION_MOCAP_PRESET = "realistic"

DEFAULT_SCENARIO: dict[str, Any] = {
    "name": "default",
    "description": "Two drones, 3 m apart, surround a ground vehicle driving a square path (paper Fig. 13).",
    "duration_s": 70.0,
    "vehicles": [
        {"autopilot": "px4", "start_m": [-2.5, -0.5, 0.0], "yaw_deg": 0.0},
        {"autopilot": "px4", "start_m": [2.5, 0.5, 0.0], "yaw_deg": 180.0},
    ],
    "fleet": {
        "formation": {
            "target_distance_m": 1.5,
            "circling_rate_rad_s": 0.3,
            "direction": "ccw",
            "altitude_m": 1.5,
        },
    },
    "target": {
        "kind": "waypoints",
        "waypoints_m": [[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [1.5, 1.5, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, 0.0]],
        "speed_m_s": 0.3,
        "start_time_s": 35.0,
    },
    # the thresholds of configs/moving-target.yaml: the target moves at 0.3 m/s
    "criteria": {"target_distance_rms_max_m": 0.4, "settle_distance_tol_m": 0.45},
}

_TOP = {
    "name",
    "description",
    "duration_s",
    "vehicles",
    "fleet",
    "target",
    "disturbances",
    "sim",
    "criteria",
    "evaluation",
}
_VEHICLE = {"autopilot", "start_m", "yaw_deg", "estimate", "params"}
_EVAL = {"start_after_track_s"}


@dataclass
class ScenarioVehicle:
    sysid: int
    autopilot: str = "px4"
    start_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    #: the autopilot's navigation estimate: fused from the forwarded mocap, as on a mocap rig
    estimate: str = "vision"
    params: dict = field(default_factory=dict)


@dataclass
class Scenario:
    name: str
    description: str
    duration_s: float
    vehicles: list[ScenarioVehicle]
    fleet: dict
    target: dict
    disturbances: list
    sim: dict
    criteria: Criteria
    start_after_track_s: float = 0.0
    source: str = "<default>"


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def parse_scenario(raw: Any, source: str) -> Scenario:
    """Check the scenario's own keys (every problem at once) and build a :class:`Scenario`."""
    probs: list[tuple[str, str, str]] = []

    def bad(key: str, why: str) -> None:
        probs.append((source, key, why))

    if not isinstance(raw, dict):
        raise ConfigError([(source, "", f"a scenario must be a mapping, got {type(raw).__name__}")])
    for k in raw:
        if k not in _TOP:
            bad(str(k), f"unknown key (allowed: {', '.join(sorted(_TOP))})")
    name = raw.get("name", os.path.splitext(os.path.basename(source))[0])
    if not isinstance(name, str) or not name or any(c in name for c in "/\\ "):
        bad("name", f"must be a word without spaces or slashes, got {name!r}")
    duration = raw.get("duration_s", 60.0)
    if not _number(duration) or not 1.0 <= duration <= 3600.0:
        bad("duration_s", f"must be a number of seconds in [1, 3600], got {duration!r}")
    vehicles: list[ScenarioVehicle] = []
    vraw = raw.get("vehicles")
    if not isinstance(vraw, list) or not vraw:
        bad("vehicles", f"must be a non-empty list, got {vraw!r}")
        vraw = []
    if len(vraw) > 8:
        bad("vehicles", f"at most 8 vehicles, got {len(vraw)}")
    for i, v in enumerate(vraw):
        p = f"vehicles[{i}]"
        if not isinstance(v, dict):
            bad(p, f"must be a mapping, got {v!r}")
            continue
        for k in v:
            if k not in _VEHICLE:
                bad(f"{p}.{k}", f"unknown key (allowed: {', '.join(sorted(_VEHICLE))})")
        sv = ScenarioVehicle(sysid=i + 1)
        sv.autopilot = v.get("autopilot", "px4")
        if sv.autopilot not in ("px4", "ardupilot"):
            bad(f"{p}.autopilot", f"must be px4 or ardupilot, got {sv.autopilot!r}")
        start = v.get("start_m", [2.0 * i, 0.0, 0.0])
        if not (isinstance(start, list) and len(start) == 3 and all(_number(x) for x in start)):
            bad(f"{p}.start_m", f"must be 3 finite numbers [x_east, y_north, z_up], got {start!r}")
        else:
            sv.start_m = tuple(float(x) for x in start)
        yaw = v.get("yaw_deg", 0.0)
        if not _number(yaw):
            bad(f"{p}.yaw_deg", f"must be a number (ENU heading, 0 = east), got {yaw!r}")
        else:
            sv.yaw_deg = float(yaw)
        sv.estimate = v.get("estimate", ScenarioVehicle.estimate)
        if sv.estimate not in ("truth", "vision"):
            bad(f"{p}.estimate", f"must be truth or vision, got {sv.estimate!r}")
        sv.params = v.get("params", {}) or {}
        if not isinstance(sv.params, dict):
            bad(f"{p}.params", f"must be a mapping of autopilot parameters, got {sv.params!r}")
        vehicles.append(sv)
    for i in range(len(vehicles)):
        for j in range(i + 1, len(vehicles)):
            d = math.dist(vehicles[i].start_m, vehicles[j].start_m)
            if d < 1.5:
                bad(
                    f"vehicles[{j}].start_m", f"only {d:.2f} m from vehicles[{i}]: start at least 1.5 m apart"
                )
    sections = {}
    for key, kind, default in (
        ("fleet", dict, {}),
        ("target", dict, {"kind": "static", "position_m": [0.0, 0.0, 0.0]}),
        ("disturbances", list, []),
        ("sim", dict, {}),
        ("criteria", dict, {}),
        ("evaluation", dict, {}),
    ):
        val = raw.get(key, default)
        if val is None:
            val = default
        if not isinstance(val, kind):
            bad(key, f"must be a {'mapping' if kind is dict else 'list'}, got {val!r}")
            val = default
        sections[key] = val
    crit_fields = {f.name for f in fields(Criteria)}
    crit_kwargs = {}
    for k, v in sections["criteria"].items():
        if k not in crit_fields:
            bad(f"criteria.{k}", f"unknown criterion (allowed: {', '.join(sorted(crit_fields))})")
        elif v is not None and (not _number(v) or v < 0):
            bad(f"criteria.{k}", f"must be a non-negative number or null, got {v!r}")
        else:
            crit_kwargs[k] = v
    for k in sections["evaluation"]:
        if k not in _EVAL:
            bad(f"evaluation.{k}", f"unknown key (allowed: {', '.join(sorted(_EVAL))})")
    start_after = sections["evaluation"].get("start_after_track_s", 0.0)
    if not _number(start_after) or start_after < 0:
        bad("evaluation.start_after_track_s", f"must be a non-negative number, got {start_after!r}")
        start_after = 0.0
    for k in ("vehicles", "zenoh", "truth_csv", "target", "disturbances"):
        if k in sections["sim"]:
            bad(f"sim.{k}", "is set by the scenario runner (use the scenario's own key)")
    for k in ("vehicle", "zenoh", "peers", "log", "include"):
        if k in sections["fleet"]:
            bad(f"fleet.{k}", "is set per vehicle by the scenario runner")
    _check_world(sections["target"], sections["disturbances"], bad)
    mocap = sections["sim"].get("mocap")
    if mocap is None or (isinstance(mocap, dict) and "preset" not in mocap):
        # a mission flies a rig's mocap (latency, jitter, noise, drops) unless it says otherwise
        sections["sim"] = {**sections["sim"], "mocap": {"preset": MISSION_MOCAP_PRESET, **(mocap or {})}}
    if probs:
        raise ConfigError(probs)
    return Scenario(
        name=name,
        description=str(raw.get("description", "")),
        duration_s=float(duration),
        vehicles=vehicles,
        fleet=sections["fleet"],
        target=sections["target"],
        disturbances=sections["disturbances"],
        sim=sections["sim"],
        criteria=Criteria(**crit_kwargs),
        start_after_track_s=float(start_after),
        source=source,
    )


def _check_world(target: dict, disturbances: list, bad) -> None:
    """The target and disturbance sections, built by the simulator's own code; errors go to
    ``bad(key_path, why)`` with the path inside the scenario (``target.speeed_m_s``)."""
    from sim.target import target_from_config

    try:
        target_from_config(target)
    except (ValueError, TypeError, KeyError) as e:
        key, why = _target_key_path(target, str(e))
        bad(key, why)
    if disturbances:
        from sim.disturbances import disturbances_from_config

        try:
            disturbances_from_config(disturbances)
        except (ValueError, TypeError, KeyError) as e:
            m = re.search(r"disturbances?\[(\d+)\]", str(e))
            bad(f"disturbances[{m.group(1)}]" if m else "disturbances", str(e))


def _target_key_path(target: dict, msg: str) -> tuple[str, str]:
    """The key path inside the scenario that ``target_from_config``'s message ``msg`` is about,
    and the message with a hint when a missing key looks like a misspelt one the file has."""
    unknown = re.search(r"unknown key\(s\) ([\w, ]+)", msg)
    if unknown:
        return f"target.{unknown.group(1).split(',')[0].strip()}", msg
    missing = re.search(r"missing key\(s\) ([\w, ]+)", msg)
    if missing:
        names = [n.strip() for n in missing.group(1).split(",")]
        given = [str(k) for k in target if k != "kind"]
        for name in names:
            close = difflib.get_close_matches(name, given, n=1)
            if close:
                return f"target.{close[0]}", f"{msg} (is {close[0]!r} a misspelling of {name!r}?)"
        return "target", msg
    if "target.kind" in msg:
        return "target.kind", msg
    for k in sorted((str(k) for k in target), key=len, reverse=True):
        if re.search(rf"\b{re.escape(k)}\b", msg):
            return f"target.{k}", msg
    return "target", msg


def load_scenario(path: str | None) -> Scenario:
    """Read a scenario file (``None``: the built-in default). Raises ConfigError."""
    if path is None:
        # a copy: the Scenario keeps references to its sections, which callers may change
        return parse_scenario(copy.deepcopy(DEFAULT_SCENARIO), "<default scenario>")
    try:
        with open(path, encoding="utf-8") as f:
            raw = yaml.safe_load(f)
    except OSError as e:
        raise ConfigError([(path, "", f"cannot read: {e.strerror or e}")]) from None
    except yaml.YAMLError as e:
        raise ConfigError([(path, "", f"invalid YAML: {e}")]) from None
    return parse_scenario(raw, path)
