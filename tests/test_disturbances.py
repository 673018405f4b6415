"""Pushes as drags (``duration_s``): the profile, the config, and a dragged vehicle in the world."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.config import parse_config
from sim.disturbances import disturbances_from_config, drag_speed_factor
from sim.world import World


def test_the_hand_starts_and_ends_at_rest_and_covers_the_displacement():
    n = 10_000
    taus = [(k + 0.5) / n for k in range(n)]
    assert sum(drag_speed_factor(t) for t in taus) / n == pytest.approx(1.0, abs=1e-9)
    assert drag_speed_factor(0.0) == 0.0 and drag_speed_factor(1.0) == 0.0
    assert drag_speed_factor(-0.1) == 0.0 and drag_speed_factor(0.5) == pytest.approx(2.0)


@pytest.mark.parametrize("bad, fragment", [(-1.0, "[0, 10]"), (11.0, "[0, 10]"), (math.nan, "duration_s")])
def test_a_bad_duration_is_named(bad, fragment):
    with pytest.raises(ValueError) as e:
        disturbances_from_config(
            [{"kind": "push", "t_s": 1.0, "vehicle_id": 1, "displacement_m": [1, 0, 0], "duration_s": bad}]
        )
    assert "disturbances[0]" in str(e.value) and fragment in str(e.value)


def test_a_dragged_vehicle_moves_smoothly_and_is_let_go_at_rest():
    t_drag = 8.0
    cfg = parse_config(
        {
            "vehicles": [{"start_enu_m": [0.0, 0.0, 0.0]}],
            "zenoh": {"enabled": False},
            "disturbances": [
                {
                    "kind": "push",
                    "t_s": t_drag,
                    "vehicle_id": 1,
                    "displacement_m": [0.0, -1.0, 0.0],
                    "duration_s": 1.0,
                }
            ],
        }
    )
    w = World(cfg, network=False)
    w.step()
    ap = w.vehicles[0].autopilot
    assert ap.arm()[0]
    ap.on_takeoff_command(math.nan)
    s = w.vehicles[0].vehicle.state
    while w.t_s < t_drag:
        w.step()
    assert s.p_m[2] > 1.0 and abs(s.p_m[1]) < 0.05, s.p_m  # hovering over its start
    y_start, top_speed, top_step = float(s.p_m[1]), 0.0, 0.0
    while w.t_s < t_drag + 1.0:
        y0 = float(s.p_m[1])
        w.step()
        top_step = max(top_step, abs(float(s.p_m[1]) - y0))
        top_speed = max(top_speed, float(np.hypot(*s.v_m_s[:2])))
    w.step()  # the hand lets go
    assert float(s.p_m[1]) - y_start == pytest.approx(-1.0, abs=0.02)
    assert top_speed == pytest.approx(2.0, rel=0.05)  # twice the mean speed of 1 m/s
    assert top_step <= 2.1 * w.dt_s  # never a jump: at most the peak speed per step
    assert float(np.hypot(*s.v_m_s[:2])) < 0.05  # let go at rest
