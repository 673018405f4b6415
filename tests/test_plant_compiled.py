"""The compiled real-time plant step (sim.plant.CompiledPlant, sim/_inner_c.c ``plant_step``)
against the reference (sim.plant.InnerLoopPlant) as sim.vehicle.SimVehicle steps them: random
states and commands, motors switched off and on, external forces, pushes, touchdowns and
parameter changes over thousands of steps, for both autopilots' inner loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from sim.airframe import PRESETS, preset
from sim.plant import COMPILED_PLANT
from sim.vehicle import SimVehicle

needs_compiled = pytest.mark.skipif(
    not COMPILED_PLANT, reason="the compiled plant step was not built (no C compiler)"
)

#: relative tolerance of the comparison (floating-point round-off over the whole run)
RTOL = 1e-12

_PARAM_CHANGES = {
    "px4": {
        "MC_ROLL_P": 4.0,
        "MC_ROLLRATE_P": 0.25,
        "MC_RR_INT_LIM": 0.05,
        "MC_PR_INT_LIM": 0.02,
        "THR_MDL_FAC": 0.1,
    },
    "ardupilot": {
        "ATC_ANG_RLL_P": 3.0,
        "ATC_RAT_RLL_I": 0.3,
        "ATC_RAT_RLL_IMAX": 0.05,
        "ATC_RAT_PIT_IMAX": 0.02,
    },
}
_CURVE_PARAM = {"px4": "THR_MDL_FAC", "ardupilot": "MOT_THST_EXPO"}


def _pair(af, inner_loop: str, p0, yaw: float, roll: float) -> tuple[SimVehicle, SimVehicle]:
    ref = SimVehicle(af, p0, yaw, roll, inner_loop=inner_loop, compiled=False)
    comp = SimVehicle(af, p0, yaw, roll, inner_loop=inner_loop, compiled=True)
    return ref, comp


def _state(v: SimVehicle) -> np.ndarray:
    return v.state.as_vector()


def _close(a, b) -> bool:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return bool(np.all(np.abs(a - b) <= RTOL * np.maximum(1.0, np.abs(b))))


@needs_compiled
def test_simvehicle_uses_the_compiled_plant_where_built_and_the_reference_on_request():
    af = PRESETS["default-1kg"]
    assert SimVehicle(af, [0, 0, 0], inner_loop="px4").compiled_plant is not None
    assert SimVehicle(af, [0, 0, 0], inner_loop="px4", compiled=False).compiled_plant is None
    # the paper's eq. 16 vehicle has no plant to compile
    assert SimVehicle(af, [0, 0, 0], inner_loop="paper").compiled_plant is None


def test_reference_plant_steps_without_the_extension():
    # the pure path a build without a C compiler uses: a hover-thrust command lifts off
    af = PRESETS["default-1kg"]
    v = SimVehicle(af, [0.0, 0.0, 0.0], inner_loop="px4", compiled=False)
    for _ in range(1500):
        v.step(0.001, quat.IDENTITY.copy(), 0.7 * af.max_thrust_n)
    assert v.compiled_plant is None
    assert v.state.p_m[2] > 0.1


@needs_compiled
@pytest.mark.parametrize("inner_loop", ["px4", "ardupilot"])
@pytest.mark.parametrize("airframe", ["default-1kg", "micro-250g", "quad-2.5kg"])
@pytest.mark.parametrize("seed", range(3))
def test_compiled_plant_matches_the_reference_step_for_step(inner_loop, airframe, seed):
    rng = np.random.default_rng(1000 * seed + 7 * len(airframe) + len(inner_loop))
    # a true hover thrust off the nominal and battery sag: the motor model's every term
    af = preset(airframe, thrust_scale=float(rng.uniform(0.85, 1.15)), thrust_sag_per_min=0.05)
    on_ground_start = seed == 0
    p0 = [0.0, 0.0, 0.0]
    if not on_ground_start:
        p0 = [*rng.uniform(-1, 1, 2).tolist(), float(rng.uniform(0.5, 3.0))]
    ref, comp = _pair(
        af, inner_loop, p0, float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(-0.3, 0.3))
    )
    if not on_ground_start:
        v0 = rng.normal(size=3)
        w0 = rng.normal(size=3)
        for v in (ref, comp):
            v.state.v_m_s[:] = v0
            v.state.omega_rad_s[:] = w0
            v.on_ground = False
    dt = 0.001
    hover_n = af.mass_kg * af.gravity_m_s2
    q_d = quat.IDENTITY.copy()
    thrust_n = hover_n
    touchdowns = airborne = off_steps = 0
    for k in range(6000):
        phase = k // 250
        if k % 250 == 0:
            kind = rng.integers(0, 6)
            if kind == 0:
                q_d = None  # motors off: the inner loop stops, the motors spin down
            elif kind == 1:  # a big attitude step, thrust past both ends (mixer saturation)
                q_d = quat.normalize(rng.normal(size=4) * [3, 1, 1, 1])
                thrust_n = float(rng.uniform(-0.1, 1.1)) * af.max_thrust_n
            else:  # near level, near hover: the vehicle flies, lands, takes off again
                q_d = quat.normalize(np.array([1.0, *rng.normal(size=3) * 0.1]))
                thrust_n = hover_n * float(rng.uniform(0.6, 1.5))
            f = rng.normal(size=3) * (2.0 if phase % 3 == 0 else 0.0)
            for v in (ref, comp):
                v.ext_force_n = f.copy()
        if k % 1700 == 850:  # a PARAM_SET: new gains, tighter integrator limits, thrust curve
            params = dict(_PARAM_CHANGES[inner_loop])
            params[_CURVE_PARAM[inner_loop]] = float(rng.uniform(0.0, 0.5))
            for v in (ref, comp):
                v.plant.configure(params, params[_CURVE_PARAM[inner_loop]])
        if k % 1300 == 1000:  # a push
            d, j = rng.normal(size=3) * 0.3, rng.normal(size=3)
            for v in (ref, comp):
                v.push(d, j)
        qd = None if q_d is None else q_d.copy()
        a = ref.step(dt, qd, thrust_n)
        b = comp.step(dt, None if q_d is None else q_d.copy(), thrust_n)
        assert (a.on_ground, a.touchdown) == (b.on_ground, b.touchdown), k
        assert _close(b.touchdown_speed_m_s, a.touchdown_speed_m_s), k
        assert _close(_state(comp), _state(ref)), (k, _state(comp) - _state(ref))
        assert _close(comp.thrust_n, ref.thrust_n), k
        assert _close(comp.torque_nm, ref.torque_nm), k
        touchdowns += a.touchdown
        airborne += not a.on_ground
        off_steps += q_d is None
    # the run exercised what it claims to
    assert airborne > 1000 and off_steps > 0
    # the inner loops' own states agree at the end too (PX4: the rate integrators)
    if inner_loop == "px4":
        x = comp.compiled_plant.x
        assert _close(x[20:23], ref.plant.inner.rate.integral)
        assert _close(x[23:27], ref.plant.motors.thrust_frac)


@needs_compiled
@pytest.mark.parametrize("inner_loop", ["px4", "ardupilot"])
def test_compiled_plant_reports_a_hard_touchdown_as_the_reference(inner_loop):
    # falling with the motors off from 3 m: the touchdown speed the crash detector reads
    af = PRESETS["default-1kg"]
    ref, comp = _pair(af, inner_loop, [0.0, 0.0, 3.0], 0.0, 0.0)
    for v in (ref, comp):
        v.on_ground = False
    seen = None
    for k in range(3000):
        a = ref.step(0.001, None, 0.0)
        b = comp.step(0.001, None, 0.0)
        assert (a.on_ground, a.touchdown) == (b.on_ground, b.touchdown), k
        if a.touchdown:
            seen = (a.touchdown_speed_m_s, b.touchdown_speed_m_s)
    assert seen is not None and seen[0] > 7.0
    assert _close(seen[1], seen[0])


def test_without_the_extension_the_world_steps_the_python_plant(monkeypatch):
    # what an install without a C compiler does: every vehicle on the reference plant, and from
    # PLANT_BATCH_MIN vehicles of one plant up the vectorised batch of it
    import sim.vehicle
    import sim.world
    from sim.config import parse_config
    from sim.world import World

    monkeypatch.setattr(sim.vehicle, "COMPILED_PLANT", False)
    n = sim.world.PLANT_BATCH_MIN
    cfg = parse_config(
        {
            "vehicles": [{"start_enu_m": [2.0 * i, 0.0, 0.0]} for i in range(n)],
            "vehicle_defaults": {"inner_loop": "px4", "airframe": {"preset": "default-1kg"}},
            "zenoh": {"enabled": False},
        }
    )
    w = World(cfg, network=False)
    assert all(wv.vehicle.compiled_plant is None for wv in w.vehicles)
    assert len(w.groups) == 1 and not w._singles
    ap = w.vehicles[0].autopilot
    assert ap.arm()[0]
    assert ap.on_takeoff_command(math.nan)[1] is None
    for _ in range(1500):
        w.step()
    assert w.vehicles[0].vehicle.state.p_m[2] > 0.5  # the batched Python plant flies it
    assert w.vehicles[1].vehicle.state.p_m[2] == 0.0
