"""The vectorised realistic plant (sim/batch_plant.py) against the scalar reference
(sim/plant.py with sim/inner, sim/actuators, sim/dynamics), step by step to 1e-9."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from sim.actuators import MIX_FACTORS, curve_inverse, mix
from sim.airframe import preset
from sim.batch_plant import BatchPlant
from sim.batch_plant import curve_inverse as batch_curve_inverse
from sim.batch_plant import mix as batch_mix
from sim.batch_plant import sqrt_controller as batch_sqrt
from sim.config import parse_config
from sim.dynamics import RigidBodyState
from sim.inner.ardupilot import sqrt_controller
from sim.plant import COMPILED_PLANT, InnerLoopPlant
from sim.vehicle import BatchPlantPhysics
from sim.world import World

DT = 0.002


def _random_q(rng, max_angle_rad: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return quat.from_axis_angle(axis / np.linalg.norm(axis), rng.uniform(0.0, max_angle_rad))


@pytest.mark.parametrize("loop", ["px4", "ardupilot"])
@pytest.mark.parametrize("af_name", ["default-1kg", "micro-250g"])
def test_batch_plant_equals_the_scalar_plant_step_by_step(loop, af_name):
    """Random attitude steps (some beyond 90°, some flipped), thrust from idle to full (mixer
    saturation), motors switched off and on, ground contact, gusts and per-vehicle gains."""
    rng = np.random.default_rng(7)
    n = 5
    af = preset(af_name, thrust_sag_per_min=0.05, thrust_scale=0.93)
    gain_key = "MC_ROLL_P" if loop == "px4" else "ATC_ANG_RLL_P"
    params = [{}, {gain_key: 3.0}, {}, {gain_key: 9.0}, {}]
    if loop == "ardupilot":
        params[2] = {"ATC_RATE_FF_ENAB": 0.0, "ATC_RATE_Y_MAX": 60.0}
    else:
        params[2] = {"MC_YAW_WEIGHT": 1.0, "MC_YAWRATE_MAX": 60.0}
    scalar = [InnerLoopPlant(af, loop, params[k], curve_fac=0.2 if k == 4 else None) for k in range(n)]
    batched = [InnerLoopPlant(af, loop, params[k], curve_fac=0.2 if k == 4 else None) for k in range(n)]
    bp = BatchPlant(af, batched)
    states = []
    for k in range(n):
        s = RigidBodyState(p_m=np.array([k * 2.0, 0.0, 5.0 if k else 0.0]), q=_random_q(rng, 0.3))
        if k == 0:
            s.q = quat.IDENTITY.copy()
        states.append(s)
        bp.x[:, k] = s.as_vector()
    on_ground = [s.p_m[2] <= 1e-9 for s in states]
    q_d = [_random_q(rng, 1.0) for _ in range(n)]
    thrust = np.full(n, af.hover_thrust_norm)
    on = np.ones(n, dtype=bool)
    saw_sat = saw_full_attitude = 0
    for i in range(2500):
        if i % 100 == 0:
            for k in range(n):
                q_d[k] = _random_q(rng, 3.0 if rng.uniform() < 0.2 else 0.8)
                thrust[k] = rng.choice([0.0, af.hover_thrust_norm, 0.8, 1.0])
            on = rng.uniform(size=n) > 0.2
            on[1] = True
        if i == 1200:
            # a parameter set on one vehicle mid-flight reaches only its batched column
            scalar[3].configure({gain_key: 4.0})
            batched[3].configure({gain_key: 4.0})
        ext = rng.normal(scale=2.0, size=(3, n)) if 500 <= i < 900 else None
        qd = np.array(q_d).T
        g_before = np.array(on_ground)
        for k in range(n):
            f = (0.0, 0.0, 0.0) if ext is None or on_ground[k] else tuple(ext[:, k])
            info = scalar[k].step(states[k], q_d[k] if on[k] else None, float(thrust[k]), DT, f, on_ground[k])
            on_ground[k] = info.on_ground
        og_b, _, _ = bp.step(qd, on, thrust, DT, ext, g_before)
        for k in range(n):
            ref = states[k].as_vector()
            assert bp.x[:, k] == pytest.approx(ref, abs=1e-9), (i, k)
            assert bp.thrust_n[k] == pytest.approx(scalar[k].thrust_n, abs=1e-9)
        assert list(og_b) == on_ground
        saw_sat += int(bp.sat_pos.any() or bp.sat_neg.any())
        saw_full_attitude += int(any(quat.angle_between(states[k].q, q_d[k]) > 2.0 for k in range(n)))
    # the comparison went through the mixer's saturation and large attitude errors
    assert saw_sat > 50 and saw_full_attitude > 50


def test_batch_components_equal_scalar_on_random_inputs():
    rng = np.random.default_rng(3)
    n = 400
    thrust = rng.choice([0.0, 0.05, 0.5, 0.95, 1.0, 1.2], size=n)
    u = rng.normal(scale=0.6, size=(3, n))
    for flavour, factors in MIX_FACTORS.items():
        f, sp, sn = batch_mix(thrust, u, factors)
        for k in range(n):
            fs, sps, sns = mix(float(thrust[k]), u[:, k], factors)
            assert f[:, k] == pytest.approx(fs, abs=1e-12), (flavour, k)
            assert tuple(sp[:, k]) == sps and tuple(sn[:, k]) == sns
    t = rng.uniform(-0.2, 1.2, size=(4, n))
    fac = rng.choice([0.0, 1e-7, 0.3, 1.0], size=n)
    c = batch_curve_inverse(t, fac)
    for k in range(n):
        for i in range(4):
            assert c[i, k] == pytest.approx(curve_inverse(float(t[i, k]), float(fac[k])), abs=1e-12)
    e = rng.normal(scale=2.0, size=(3, n))
    p = rng.choice([0.0, 4.5, 6.7], size=(3, n))
    a = rng.choice([0.0, 5.0, 19.0], size=(3, n))
    r = batch_sqrt(e, p, a, DT)
    for k in range(n):
        for i in range(3):
            assert r[i, k] == pytest.approx(sqrt_controller(e[i, k], p[i, k], a[i, k], DT), abs=1e-12)


def _world(batch: bool, flavour: str, compiled_plant: bool | None = None) -> World:
    cfg = parse_config(
        {
            "vehicles": [{"flavour": flavour, "start_enu_m": [2.0 * i, 0.0, 0.0]} for i in range(4)],
            "vehicle_defaults": {"inner_loop": "own", "airframe": {"preset": "default-1kg"}},
            "zenoh": {"enabled": False},
            "disturbances": [{"kind": "gust", "t_start_s": 2.0, "duration_s": 1.0, "force_n": [0.5, 0, 0]}],
        }
    )
    w = World(cfg, network=False, batch=batch, compiled_plant=compiled_plant)
    w.step()
    for wv in w.vehicles[:3]:
        if flavour == "ardupilot":
            assert wv.autopilot.set_mode("GUIDED")[0]
        assert wv.autopilot.arm()[0]
        assert wv.autopilot.on_takeoff_command(math.nan)[1] is None
    return w


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_world_batches_own_inner_loops_and_flies_as_the_scalar_path(flavour, monkeypatch):
    import sim.world

    assert not _world(True, flavour, False).groups  # 4 vehicles: the scalar path is cheaper
    monkeypatch.setattr(sim.world, "PLANT_BATCH_MIN", 4)
    # the vectorised plant batches the Python plants; a compiled plant steps each vehicle alone
    a, b = _world(True, flavour, False), _world(False, flavour)
    assert not _world(True, flavour).groups or not COMPILED_PLANT
    assert len(a.groups) == 1 and isinstance(a.groups[0][1], BatchPlantPhysics) and not a._singles
    assert not b.groups
    for i in range(2500):
        a.step()
        b.step()
        if i % 50 == 0 or i > 2400:
            for va, vb in zip(a.vehicles, b.vehicles, strict=True):
                assert va.vehicle.state.as_vector() == pytest.approx(
                    vb.vehicle.state.as_vector(), abs=1e-9
                ), i
                assert va.vehicle.on_ground == vb.vehicle.on_ground
                assert va.autopilot.mode == vb.autopilot.mode
    assert a.vehicles[0].vehicle.state.p_m[2] > 2.0
    assert a.vehicles[3].vehicle.state.p_m[2] == 0.0  # never armed: stayed on the ground
