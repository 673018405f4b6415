"""Scenario files: every problem named with its key path; `flightd sim` exits 2 on a bad file."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from flightd.errors import ConfigError
from sim.scenario.scenario import DEFAULT_SCENARIO, load_scenario, parse_scenario


def test_default_scenario_is_two_drones_3m_apart_moving_target():
    sc = load_scenario(None)
    assert len(sc.vehicles) == 2
    assert sc.fleet["formation"]["target_distance_m"] == 1.5  # 3 m between the two drones
    assert sc.target["kind"] == "waypoints"


@pytest.mark.parametrize(
    ("patch", "key", "needle"),
    [
        ({"duration_s": -3}, "duration_s", "[1, 3600]"),
        ({"vehicles": []}, "vehicles", "non-empty"),
        ({"vehicles": [{"autopilot": "inav"}]}, "vehicles[0].autopilot", "px4 or ardupilot"),
        ({"vehicles": [{"start_m": [0, 0]}]}, "vehicles[0].start_m", "3 finite numbers"),
        (
            {"vehicles": [{"start_m": [0, 0, 0]}, {"start_m": [0.5, 0, 0]}]},
            "vehicles[1].start_m",
            "1.5 m apart",
        ),
        ({"vehicles": [{"wings": 2}]}, "vehicles[0].wings", "unknown key"),
        ({"criteria": {"heading_error_max_deg": "small"}}, "criteria.heading_error_max_deg", "non-negative"),
        ({"criteria": {"bogus": 1}}, "criteria.bogus", "unknown criterion"),
        ({"fleet": {"zenoh": {}}}, "fleet.zenoh", "set per vehicle"),
        ({"sim": {"vehicles": []}}, "sim.vehicles", "set by the scenario runner"),
        ({"colour": "red"}, "colour", "unknown key"),
    ],
)
def test_each_problem_is_named(patch, key, needle):
    raw = {**DEFAULT_SCENARIO, **patch}
    with pytest.raises(ConfigError) as exc:
        parse_scenario(raw, "s.yaml")
    hits = [p for p in exc.value.problems if p[1] == key]
    assert hits, exc.value.problems
    assert needle in hits[0][2]
    assert hits[0][0] == "s.yaml"


def test_several_problems_reported_at_once():
    raw = {**DEFAULT_SCENARIO, "duration_s": 0, "colour": 1}
    with pytest.raises(ConfigError) as exc:
        parse_scenario(raw, "s.yaml")
    assert {p[1] for p in exc.value.problems} >= {"duration_s", "colour"}


def test_flightd_sim_exits_2_on_a_bad_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"vehicles": [{"autopilot": "inav"}]}))
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "sim", str(bad), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "vehicles[0].autopilot" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "sim", str(tmp_path / "missing.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "cannot read" in r.stderr
    notyaml = tmp_path / "x.yaml"
    notyaml.write_text("vehicles: [unclosed")
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "sim", str(notyaml)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "invalid YAML" in r.stderr


_WAYPOINTS = {"kind": "waypoints", "waypoints_m": [[0, 0, 0], [1, 0, 0]], "speed_m_s": 0.3}


@pytest.mark.parametrize(
    ("target", "key", "needle"),
    [
        ({**_WAYPOINTS, "colour": "red"}, "target.colour", "unknown key"),
        (
            {"kind": "waypoints", "waypoints_m": [[0, 0, 0], [1, 0, 0]], "speeed_m_s": 0.3},
            "target.speeed_m_s",
            "misspelling of 'speed_m_s'",
        ),
        ({**_WAYPOINTS, "loop": 3}, "target.loop", "loop"),
        ({"kind": "boat"}, "target.kind", "must be one of"),
    ],
)
def test_bad_target_key_is_named_in_the_scenario(target, key, needle):
    with pytest.raises(ConfigError) as exc:
        parse_scenario({**DEFAULT_SCENARIO, "target": target}, "s.yaml")
    hits = [p for p in exc.value.problems if p[1] == key]
    assert hits, exc.value.problems
    assert hits[0][0] == "s.yaml" and needle in hits[0][2]


def test_flightd_sim_names_the_scenario_file_for_a_bad_target_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**DEFAULT_SCENARIO, "target": {**_WAYPOINTS, "colour": "red"}}))
    r = subprocess.run(
        [sys.executable, "-m", "flightd.cli", "sim", str(bad), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert f"{bad}: target.colour: " in r.stderr
    assert "sim.yaml" not in r.stderr


def test_the_default_scenario_is_a_fresh_copy_each_time():
    from sim.scenario.scenario import load_scenario

    a = load_scenario(None)
    a.fleet["formation"]["target_distance_m"] = 9.0
    b = load_scenario(None)
    assert b.fleet["formation"]["target_distance_m"] == 1.5
    assert len(b.vehicles) == 2
