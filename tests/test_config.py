"""flightd.config: every class of bad config is reported with file, key path and reason."""

from __future__ import annotations

import os
import textwrap

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.config import check_files, load_vehicle_config, make_planner_params, validate
from flightd.errors import ConfigError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = os.path.join(REPO, "configs")

BASE = {
    "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
    "zenoh": {"listen": ["tcp/127.0.0.1:7451"], "connect": ["tcp/127.0.0.1:7447"]},
}


def write(tmp_path, name: str, data) -> str:
    path = tmp_path / name
    if isinstance(data, str):
        path.write_text(textwrap.dedent(data))
    else:
        path.write_text(yaml.safe_dump(data))
    return str(path)


def merged(**sections):
    out = {k: dict(v) for k, v in BASE.items()}
    for k, v in sections.items():
        if isinstance(v, dict):
            out.setdefault(k, {}).update(v)
        else:
            out[k] = v
    return out


def keys_of(problems):
    return [k for _, k, _ in problems]


def test_minimal_config_fills_defaults(tmp_path):
    cfg = load_vehicle_config(write(tmp_path, "v.yaml", BASE))
    assert cfg.vehicle_id == 1 and cfg.body == "uav1"
    assert cfg.mocap_self_key == "mocap/uav1/pose"
    assert cfg.control.rate_hz == 100.0 and cfg.planner.rate_hz == 20.0
    assert cfg.safety.failsafe == "land"
    assert cfg.mavlink_port == 14541
    np.testing.assert_allclose(cfg.control.gains.k_a, [2.0, 2.0, 2.0])


def test_example_configs_are_valid_together():
    files = [os.path.join(CONFIGS, f) for f in ("vehicle-sim-1.yaml", "vehicle-sim-2.yaml")]
    configs, problems = check_files(files)
    assert problems == []
    assert [c.vehicle_id for c in configs] == [1, 2]
    assert {c.formation.slot for c in configs} == {0, 1}
    # the include supplied the shared values
    assert configs[0].formation.altitude_m == 1.5 and configs[0].safety.geofence_max_m[2] == 4.0


@pytest.mark.parametrize(
    "sections, key, words",
    [
        ({"vehicle": {"hover_thrust": 0.5}}, "vehicle.hover_thrust", "unknown key"),
        ({"contrl": {"rate_hz": 50}}, "contrl", "did you mean control"),
        ({"control": {"rate_hz": "fast"}}, "control.rate_hz", "expected a number"),
        ({"mission": {"autostart": "yes"}}, "mission.autostart", "true or false"),
        ({"vehicle": {"id": 1.5}}, "vehicle.id", "integer"),
        ({"control": {"rate_hz": 5000}}, "control.rate_hz", "<= 500"),
        ({"safety": {"mocap_timeout_s": -1}}, "safety.mocap_timeout_s", "> 0"),
        ({"safety": {"failsafe": "explode"}}, "safety.failsafe", "one of land, hold"),
        ({"control": {"k_b": [1, 1]}}, "control.k_b", "3 numbers"),
        ({"control": {"a_xy": 1.5}}, "control", "a_xy > 2 k_bx b_xy"),
        ({"control": {"a_z": 11.0}}, "control", "thrust could reverse"),
        ({"safety": {"max_tilt_deg": 10}}, "control", "worst-case tilt"),
        ({"planner": {"max_speed_m_s": 2.0}}, "planner.max_speed_m_s", "cruise speed"),
        ({"formation": {"slot": 2, "slots": 2}, "peers": [2]}, "formation.slot", "outside 0..1"),
        ({"formation": {"slots": 3}, "peers": [2]}, "formation.slots", "1 + 1 peers"),
        ({"peers": [1]}, "peers[0]", "own peer"),
        ({"vehicle": {"mavlink_url": "udpin://:14541"}}, "vehicle.mavlink_url", "host is required"),
        ({"vehicle": {"mavlink_url": "udpin://localhost:14541"}}, "vehicle.mavlink_url", "127.0.0.1"),
        ({"vehicle": {"mavlink_url": "http://x"}}, "vehicle.mavlink_url", "not a MAVSDK URL"),
        ({"zenoh": {"listen": ["127.0.0.1:7447"]}}, "zenoh.listen[0]", "not a Zenoh endpoint"),
        ({"zenoh": {"listen": ["tcp/127.0.0.1:14541"]}}, "zenoh.listen[0]", "port clash"),
        ({"zenoh": {"config_file": "nope.json5"}}, "zenoh.config_file", "file not found"),
        (
            {"safety": {"geofence_min_m": [0, 0, 0], "geofence_max_m": [1, -1, 3]}},
            "safety.geofence_max_m",
            "y: max -1 must be above min 0",
        ),
        ({"formation": {"altitude_m": 8.0}}, "formation.altitude_m", "outside the geofence"),
        ({"planner": {"rate_hz": 50}, "control": {"rate_hz": 40}}, "planner.rate_hz", "above control rate"),
        ({"safety": {"loop_budget_s": 0.005}}, "safety.loop_budget_s", "two control periods"),
        (
            {
                "control": {"rate_hz": 400, "trigger": "mocap", "mocap_window_ms": 1.0},
                "safety": {"loop_budget_s": 0.1},
            },
            "control.mocap_window_ms",
            "quarter of the control period",
        ),
        ({"control": {"trigger": "event"}}, "control.trigger", "one of timer, mocap"),
        ({"control": {"trigger": "mocap", "mocap_window_ms": 0.1}}, "control.mocap_window_ms", ">= 0.2"),
        (
            {"control": {"trigger": "mocap", "mocap_window_ms": 1.0, "mocap_hold_ms": -1.2}},
            "control.mocap_hold_ms",
            "must lie within the window (-1 to 1 ms)",
        ),
        (
            {"control": {"trigger": "mocap", "mocap_window_ms": 1.0, "mocap_jitter_budget_ms": 1.2}},
            "control.mocap_jitter_budget_ms",
            "at most the window (1 ms)",
        ),
        (
            {"control": {"trigger": "mocap", "mocap_jitter_budget_ms": -0.1}},
            "control.mocap_jitter_budget_ms",
            "must be >= 0",
        ),
        ({"vehicle": {"max_thrust_n": 5.0}}, "vehicle.max_thrust_n", "cannot lift"),
    ],
)
def test_each_bad_value_names_its_key(tmp_path, sections, key, words):
    path = write(tmp_path, "v.yaml", merged(**sections))
    cfg, problems = validate(path)
    assert cfg is None
    hits = [(f, k, r) for f, k, r in problems if k == key]
    assert hits, f"no problem for {key}: {problems}"
    assert any(words in r for _, _, r in hits), hits
    assert all(f == path for f, _, _ in hits)


def test_missing_required_keys(tmp_path):
    _, problems = validate(write(tmp_path, "v.yaml", {"zenoh": {"listen": ["tcp/127.0.0.1:7000"]}}))
    assert {"vehicle.id", "vehicle.mavlink_url"} <= set(keys_of(problems))
    assert all("required" in r for _, k, r in problems if k.startswith("vehicle."))


def test_all_problems_reported_at_once(tmp_path):
    bad = merged(vehicle={"id": 0, "typo": 1}, control={"rate_hz": "x"}, safety={"failsafe": "no"})
    _, problems = validate(write(tmp_path, "v.yaml", bad))
    assert {"vehicle.id", "vehicle.typo", "control.rate_hz", "safety.failsafe"} <= set(keys_of(problems))


def test_not_yaml_and_not_a_mapping(tmp_path):
    _, p1 = validate(write(tmp_path, "a.yaml", "vehicle: [1, 2\n"))
    assert p1 and "not valid YAML" in p1[0][2] and "line" in p1[0][2]
    _, p2 = validate(write(tmp_path, "b.yaml", "- 1\n- 2\n"))
    assert p2 and "mapping" in p2[0][2]
    _, p3 = validate(str(tmp_path / "missing.yaml"))
    assert p3 and "file not found" in p3[0][2]


def test_include_merges_and_blames_the_right_file(tmp_path):
    fleet = write(
        tmp_path, "fleet.yaml", {"formation": {"altitude_m": 2.0, "slots": 2}, "control": {"a_xy": 1.0}}
    )
    veh = merged(include="fleet.yaml", peers=[2], formation={"slot": 1})
    path = write(tmp_path, "v.yaml", veh)
    _, problems = validate(path)
    # the bad gain came from the fleet file and is reported against it
    gain = [p for p in problems if p[1] == "control"]
    assert gain and gain[0][0] == fleet
    veh["control"] = {"a_xy": 3.0}
    cfg = load_vehicle_config(write(tmp_path, "v.yaml", veh))
    assert cfg.formation.altitude_m == 2.0 and cfg.formation.slot == 1 and cfg.formation.slots == 2


def test_include_missing_file(tmp_path):
    _, problems = validate(write(tmp_path, "v.yaml", merged(include="nope.yaml")))
    assert ("include" in keys_of(problems)) and any("file not found" in r for _, _, r in problems)


def test_fleet_checks_duplicate_slot_id_and_port_clash(tmp_path):
    a = merged(peers=[2], formation={"slots": 2, "slot": 0})
    b = merged(peers=[1], formation={"slots": 2, "slot": 0})
    b["vehicle"] = dict(b["vehicle"], id=2)  # same MAVLink port and Zenoh port as a
    pa, pb = write(tmp_path, "a.yaml", a), write(tmp_path, "b.yaml", b)
    _, problems = check_files([pa, pb])
    by_key = {(f, k): r for f, k, r in problems}
    assert "duplicate slot 0" in by_key[(pb, "formation.slot")]
    assert "port clash" in by_key[(pb, "vehicle.mavlink_url")]
    assert "port clash" in by_key[(pb, "zenoh.listen[0]")]
    b["vehicle"]["id"] = 1
    b["peers"] = [2]
    _, problems = check_files([pa, write(tmp_path, "b.yaml", b)])
    assert any(k == "vehicle.id" and "duplicate vehicle id" in r for _, k, r in problems)


def test_load_raises_config_error_with_problems(tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_vehicle_config(write(tmp_path, "v.yaml", merged(control={"rate_hz": -1})))
    assert ei.value.problems[0][1] == "control.rate_hz"
    assert "control.rate_hz" in str(ei.value)


def test_planner_params_follow_formation(tmp_path):
    cfg = load_vehicle_config(
        write(tmp_path, "v.yaml", merged(formation={"direction": "cw"}, planner={"rate_hz": 10}))
    )
    p = make_planner_params(cfg)
    assert p.circling_rate_rad_s == pytest.approx(-0.3)
    assert p.period_s == pytest.approx(0.1)
    assert p.altitude_m == cfg.formation.altitude_m


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    rate=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(10**6), 10**6),
        st.text(max_size=5),
        st.booleans(),
        st.none(),
    )
)
def test_control_rate_is_accepted_only_in_range(tmp_path, rate):
    """Property: any value of control.rate_hz is either accepted (a finite number in 20..500) or
    reported against exactly that key; nothing crashes."""
    cfg, problems = validate(write(tmp_path, "v.yaml", merged(control={"rate_hz": rate})))
    ok = (
        isinstance(rate, int | float)
        and not isinstance(rate, bool)
        and np.isfinite(rate)
        and 20 <= rate <= 500
    )
    if ok:
        # the budget rule ties loop_budget_s (0.1 s) to two periods, fine for every rate >= 20 Hz
        assert cfg is not None and cfg.control.rate_hz == float(rate)
    else:
        assert cfg is None and "control.rate_hz" in keys_of(problems)


# ---- the formation against the planner's collision hinge, and warnings -----------------------


def ring_of(n: int, **sections):
    """Vehicle 1 of an n-vehicle formation (peers 2..n), with extra section values."""
    form = {"slots": n, "slot": 0, **sections.pop("formation", {})}
    return merged(peers=list(range(2, n + 1)), formation=form, **sections)


def test_ring_spacing_is_checked_against_where_the_hinge_starts(tmp_path):
    """9 slots at 1.5 m are 1.026 m apart: above c = 1 m, but inside the hinge at c + margin =
    1.1 m, where the planner pushes every pair of neighbours apart; they never spread evenly."""
    cfg, problems = validate(write(tmp_path, "v.yaml", ring_of(9)))
    hits = [r for _, k, r in problems if k == "planner.safety_distance_m"]
    assert cfg is None and hits, problems
    assert "1.026 m" in hits[0] and "1.100 m" in hits[0] and "never spread evenly" in hits[0]
    # the margin counts: without it the same ring is outside the hinge
    cfg, problems = validate(write(tmp_path, "v.yaml", ring_of(9, planner={"collision_margin_m": 0.0})))
    assert "planner.safety_distance_m" not in keys_of(problems)


def test_ring_inside_the_moving_hinge_is_a_warning(tmp_path):
    """6 slots at 1.4 m (1.4 m apart) circling at 0.3 rad/s close on the neighbour ahead at
    0.42 cos(30°) m/s: the 1 s lookahead moves the hinge to 1.464 m, so the ring spreads but
    circles slower than asked. Allowed, and said."""
    from flightd.config import validate_all

    cfg, problems, warnings = validate_all(
        write(tmp_path, "v.yaml", ring_of(6, formation={"target_distance_m": 1.4}))
    )
    assert cfg is not None and problems == []
    hits = [r for _, k, r in warnings if k == "planner.safety_distance_m"]
    assert hits and "1.464 m" in hits[0] and "circles slower" in hits[0], warnings
    slow = ring_of(6, formation={"target_distance_m": 1.4, "circling_rate_rad_s": 0.1})
    _, _, warnings = validate_all(write(tmp_path, "v.yaml", slow))
    assert "planner.safety_distance_m" not in keys_of(warnings)


def test_elliptic_force_bound_is_reported_as_a_warning(tmp_path):
    from flightd.config import check_report

    path = write(tmp_path, "v.yaml", merged(control={"k_t": [1.0, 1.2, 1.0]}))
    configs, problems, warnings = check_report([path])
    assert problems == [] and len(configs) == 1
    assert [(f, k) for f, k, _ in warnings] == [(path, "control.k_t")]
    assert "ellipse" in warnings[0][2] and "k_ty (1.2)" in warnings[0][2]
    # and check_files still answers with (configs, problems): a warning is not a problem
    assert check_files([path])[1] == []


def test_a_warning_is_blamed_on_the_file_the_key_came_from(tmp_path):
    from flightd.config import validate_all

    fleet = write(tmp_path, "fleet.yaml", {"control": {"k_t": [1.2, 1.0, 1.0]}})
    _, problems, warnings = validate_all(write(tmp_path, "v.yaml", merged(include="fleet.yaml")))
    assert problems == [] and [(f, k) for f, k, _ in warnings] == [(fleet, "control.k_t")]
