"""The line start (configs/four-drones-line.yaml): what keeps converging neighbours apart.

Pure math (fast): the velocity lag compensation eq. 5 flies on (flightd/control/velocity.py)
against the daemon's own mocap velocity filter (flightd/vehicle/state.py), and the planner's
reference speed bound in every direction. Full stack (one run, ~40 s): four drones from the
line keep more than the safety distance c.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml

from flightd.config import load_vehicle_config
from flightd.control.velocity import VelocityLagCompensator, tilt_acceleration_xy
from flightd.geometry import quaternion as quat
from flightd.planning.surround import PlannerParams, SurroundPlanner, planner_param_violations
from flightd.vehicle.control_step import TRACK, ControlStep, Plan
from flightd.vehicle.state import MocapTrack

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
G = 9.80665
TAU = 0.04
MOCAP_DT = 1.0 / 120.0


def tilt_for(a_xy) -> np.ndarray:
    """Attitude whose thrust axis, holding altitude, accelerates at ``a_xy`` (ENU m/s²)."""
    n = np.array([a_xy[0], a_xy[1], G])
    n /= np.linalg.norm(n)
    axis = np.cross([0.0, 0.0, 1.0], n)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.array(quat.IDENTITY, dtype=float)
    ang = math.atan2(s, n[2])
    return np.concatenate([[math.cos(ang / 2)], axis / s * math.sin(ang / 2)])


def fly(x_of_t, a_of_t, duration_s: float):
    """120 Hz mocap samples of a horizontal motion through MocapTrack (τ = 0.04 s), then the
    compensator on each sample. Returns rows (t, filtered x-velocity, compensated x-velocity)."""
    track = MocapTrack(TAU)
    comp = VelocityLagCompensator(TAU, G)
    out = []
    for k in range(int(duration_s / MOCAP_DT)):
        t = k * MOCAP_DT
        q = tilt_for(a_of_t(t))
        track.update(t, [*x_of_t(t), 1.5], q, now_s=t)
        if track.samples > 2:
            vc = comp.update(t, track.velocity_m_s, q)
            out.append((t, track.velocity_m_s[0], vc[0]))
    return np.array(out)


def test_tilt_acceleration_is_g_tan_tilt_along_the_tilt():
    a = tilt_acceleration_xy(tilt_for([1.2, -0.5]), G)
    assert a == pytest.approx([1.2, -0.5], abs=1e-9)
    assert tilt_acceleration_xy(quat.IDENTITY, G) == pytest.approx([0.0, 0.0])
    # a yawed level vehicle does not accelerate
    assert tilt_acceleration_xy(quat.from_yaw(2.0), G) == pytest.approx([0.0, 0.0], abs=1e-12)
    # upside down / knife edge: no estimate
    assert tilt_acceleration_xy([0.0, 1.0, 0.0, 0.0], G) == pytest.approx([0.0, 0.0])


def test_constant_acceleration_filter_lags_tau_a_compensation_removes_it():
    a = 1.0
    r = fly(lambda t: (0.5 * a * t * t, 0.0), lambda t: (a, 0.0), 2.0)
    late = r[:, 0] > 1.0
    v_true = a * r[late, 0]
    lag_filtered = v_true - r[late, 1]
    lag_comp = v_true - r[late, 2]
    # first-order low-pass of backward differences: lag τ a + a dt/2 (44 mm/s here)
    assert lag_filtered.mean() == pytest.approx(a * (TAU + MOCAP_DT / 2), rel=0.05)
    # compensated: only the half-sample of the backward difference remains (4 mm/s)
    assert np.abs(lag_comp).max() <= a * MOCAP_DT / 2 + 1e-3


def phase_lag_deg(t, v_true, v_est, w):
    """Phase of v_est behind v_true (both sinusoids at w rad/s), by projection on sin/cos."""
    basis = np.column_stack([np.sin(w * t), np.cos(w * t)])
    ct, _, _, _ = np.linalg.lstsq(basis, v_true, rcond=None)
    ce, _, _, _ = np.linalg.lstsq(basis, v_est, rcond=None)
    lag = math.atan2(ct[1], ct[0]) - math.atan2(ce[1], ce[0])
    return math.degrees((lag + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("freq_hz", [0.5, 1.0, 2.0])
def test_phase_lag_bound_over_the_position_loop_band(freq_hz):
    """Sinusoidal motion in the band of eq. 5's loop (peak acceleration 2 m/s², the controller's
    range): the filter's phase lag is atan(ω τ) + ω dt/2; compensated, at most the half-sample
    ω dt/2 plus 0.5 deg."""
    w = 2 * math.pi * freq_hz
    amp = 2.0 / (w * w)
    r = fly(lambda t: (amp * math.sin(w * t), 0.0), lambda t: (-amp * w * w * math.sin(w * t), 0.0), 4.0)
    m = r[:, 0] > 1.0
    t = r[m, 0]
    v_true = amp * w * np.cos(w * t)
    lag_f = phase_lag_deg(t, v_true, r[m, 1], w)
    lag_c = phase_lag_deg(t, v_true, r[m, 2], w)
    half_sample = math.degrees(w * MOCAP_DT / 2)
    assert lag_f == pytest.approx(math.degrees(math.atan(w * TAU)) + half_sample, abs=1.0)
    assert abs(lag_c) <= half_sample + 0.5
    # amplitude: the filter's 1/sqrt(1 + (ω τ)²) loss is mostly recovered (within 5 %)
    gain_f = np.std(r[m, 1]) / np.std(v_true)
    gain_c = np.std(r[m, 2]) / np.std(v_true)
    assert abs(gain_c - 1.0) < abs(gain_f - 1.0) and gain_c == pytest.approx(1.0, abs=0.05)


def test_compensator_off_with_zero_tau_and_restarts_after_a_gap():
    off = VelocityLagCompensator(0.0)
    assert off.update(0.0, [0.3, 0.0, 0.1], tilt_for([2.0, 0.0])) == pytest.approx([0.3, 0.0, 0.1])
    c = VelocityLagCompensator(TAU)
    v = c.update(0.0, [0.0, 0.0, 0.2], tilt_for([2.0, 0.0]))
    assert v == pytest.approx([TAU * 2.0, 0.0, 0.2])  # vertical untouched
    c.update(0.01, [0.0, 0.0, 0.0], tilt_for([2.0, 0.0]))
    v = c.update(5.0, [0.0, 0.0, 0.0], quat.IDENTITY)  # gap: restarts from the level attitude
    assert v == pytest.approx([0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        VelocityLagCompensator(float("nan"))


def test_control_step_flies_on_the_compensated_velocity(tmp_path):
    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
    }
    p = tmp_path / "v.yaml"
    p.write_text(yaml.safe_dump(data))
    cfg = load_vehicle_config(str(p))
    tau = cfg.control.velocity_filter_tau_s
    assert tau > 0
    plan = Plan(np.array([0.0, 0.0, 1.5]), np.zeros(3), 0.0, t_s=0.0)
    level, tilted = ControlStep(cfg), ControlStep(cfg)
    for c in (level, tilted):
        c.begin(TRACK, 0.0, [0.0, 0.0, 1.5], 0.0)
    q_tilt = tilt_for([2.0, 0.0])
    sp_tilt = tilted.step(0.01, [0, 0, 1.5], [0.0, 0, 0], q_tilt, [3, 0, 0], True, plan)
    # the same force as a level vehicle whose filtered velocity already showed τ a
    sp_ref = level.step(0.01, [0, 0, 1.5], [tau * 2.0, 0, 0], quat.IDENTITY, [3, 0, 0], True, plan)
    assert sp_tilt.force_n == pytest.approx(sp_ref.force_n, abs=1e-9)
    assert sp_tilt.force_n[0] < 0  # it brakes against the motion the tilt has started


def test_reference_speed_bounded_in_every_direction():
    """Converging on the target along a diagonal: the reference moves at most max_speed_m_s;
    the square box alone ('box') lets it run at sqrt(2) times that."""
    speeds = {}
    for bound in ("disc", "box"):
        prm = PlannerParams(speed_bound=bound)
        pl = SurroundPlanner(prm, 1)
        own = np.array([-3.0, -3.0])
        top = 0.0
        for _ in range(40):
            out = pl.plan(own, (0.0, 0.0), {})
            top = max(top, float(np.linalg.norm(out.v_d_m_s[:2])))
            own = out.p_d_m[:2]  # kinematic vehicle
        speeds[bound] = top
    assert speeds["disc"] <= PlannerParams().max_speed_m_s + 1e-9
    assert speeds["box"] > 1.3 * PlannerParams().max_speed_m_s
    assert planner_param_violations(PlannerParams(speed_bound="round")) == [
        "speed_bound must be 'disc' or 'box' (got 'round')"
    ]


@pytest.mark.fullstack
def test_line_start_keeps_the_safety_distance_in_full_stack(tmp_path):
    out = str(tmp_path / "line")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "flightd.cli",
            "sim",
            os.path.join(ROOT, "configs", "four-drones-line.yaml"),
            "--out",
            out,
            "--duration",
            "15",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    path = os.path.join(out, "metrics.json")
    assert os.path.exists(path), f"no metrics.json\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    with open(path, encoding="utf-8") as f:
        m = json.load(f)
    assert m["vehicles"] == 4
    assert m["min_separation_m"] > m["criteria"]["safety_distance_m"], m["min_separation_m"]
    assert m["collisions"] == 0 and m["control_bound_violations"] == 0
    assert m["passed"], m["failures"]
    assert r.returncode == 0
