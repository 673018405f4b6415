"""While tracking, the setpoint's yaw faces the target from the measured position (target
locking), whatever yaw the plan carries; a vehicle held off its reference by a steady wind still
looks at the target. Pure: the daemon's control step alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from flightd.config import load_vehicle_config
from flightd.geometry import frames
from flightd.vehicle.control_step import TRACK, ControlStep, Plan


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "v.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
                "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
                "safety": {"geofence_min_m": [-5, -5, -0.5], "geofence_max_m": [5, 5, 4]},
                "log": {"flight_log": False},
            }
        )
    )
    return load_vehicle_config(str(path))


def _yaw_enu(sp) -> float:
    q = frames.euler_ned_deg_to_attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg)
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@pytest.mark.parametrize("offset_m", [(0.0, 0.0), (0.0, 0.3), (-0.2, -0.25)])
def test_track_yaw_faces_the_target_from_where_the_vehicle_is(cfg, offset_m):
    c = ControlStep(cfg)
    p_d = np.array([1.5, 0.0, 1.5])
    p = p_d + np.array([*offset_m, 0.0])
    c.begin(TRACK, 0.0, p, math.pi, None)
    # the plan faces the target from p_d (yaw pi); the vehicle sits at p
    plan = Plan(p_d, np.zeros(3), math.pi, 0.0)
    target = np.zeros(3)
    sp = c.step(0.01, p, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), target, True, plan)
    want = math.atan2(-p[1], -p[0])
    assert abs(math.remainder(sp.yaw_ref_rad - want, 2 * math.pi)) < 1e-9
    # the attitude sent: its heading (body x, tilted by eq. 5's force) within half a degree
    assert abs(math.remainder(_yaw_enu(sp) - want, 2 * math.pi)) < math.radians(0.5)
    # and the offset is what the plan's yaw would have got wrong
    if offset_m != (0.0, 0.0):
        assert abs(math.remainder(want - math.pi, 2 * math.pi)) > math.radians(5)
