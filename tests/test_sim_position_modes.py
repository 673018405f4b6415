"""The simulated autopilots' own position modes (TAKEOFF → HOLD / GUIDED hold, LAND) on a vehicle
whose true hover thrust is not the nominal one: the vertical integrator
(sim/position_control.py) holds the altitude, and without it (SIM_Z_ACC_I = 0) the mode holds
off its target. Lockstep worlds without sockets; plus the integrator on its own."""

from __future__ import annotations

import math

import pytest

from flightd.control.position import PositionController, PositionGains
from sim.config import parse_config
from sim.position_control import I_MAX_G, AutopilotPositionControl
from sim.world import World

TAKEOFF_ALT_M = 2.5


def _world(flavour: str, thrust_scale: float, params: dict | None = None) -> World:
    cfg = parse_config(
        {
            "vehicles": [{"flavour": flavour, **({"params": params} if params else {})}],
            "vehicle_defaults": {
                "inner_loop": "own",
                "airframe": {"preset": "default-1kg", "thrust_scale": thrust_scale},
            },
            "zenoh": {"enabled": False},
        }
    )
    return World(cfg, network=False)


def _take_off(w: World) -> None:
    ap = w.vehicles[0].autopilot
    w.step()
    if ap.FLAVOUR == "ardupilot":
        assert ap.set_mode("GUIDED")[0]
    assert ap.arm()[0]
    assert ap.on_takeoff_command(math.nan)[1] is None


def _run(w: World, duration_s: float) -> list[float]:
    zs = []
    for _ in range(round(duration_s / w.dt_s)):
        w.step()
        zs.append(float(w.vehicles[0].vehicle.state.p_m[2]))
    return zs


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("thrust_scale", [0.87, 1.15])
def test_hold_reaches_and_keeps_the_takeoff_altitude_with_a_wrong_hover_thrust(flavour, thrust_scale):
    """Hover thrust mis-set by about 15 % either way: take-off completes, and after 20 s of
    holding the altitude error is under 5 cm."""
    w = _world(flavour, thrust_scale)
    _take_off(w)
    _run(w, 8.0)
    ap = w.vehicles[0].autopilot
    assert ap.mode == ("HOLD" if flavour == "px4" else "GUIDED")
    # PX4 holds where the take-off ended (within 0.1 m of MIS_TAKEOFF_ALT), ArduPilot at the altitude
    z_hold = float(ap._hold_p_m[2])
    assert abs(z_hold - TAKEOFF_ALT_M) <= 0.1
    zs = _run(w, 20.0)
    assert abs(zs[-1] - z_hold) < 0.05, (
        f"{flavour}, scale {thrust_scale}: z = {zs[-1]:.3f} m, hold {z_hold:.3f}"
    )
    assert max(abs(z - z_hold) for z in zs[-1000:]) < 0.05
    integral = w.vehicles[0].vehicle.pos_ctrl.integral_m_s2
    # it carries the missing (or surplus) thrust: g (1/scale - 1)
    assert integral == pytest.approx(9.80665 * (1.0 / thrust_scale - 1.0), rel=0.1)


def test_the_integrator_is_not_wound_up_by_a_take_off_ramp():
    """On the nominal vehicle (paper plant) the integrator learns nothing from the position
    loop lagging the take-off ramp: the flight is the one of eq. 5 alone."""
    zs = {}
    for k_i in (0.0, 2.0):
        w = World(
            parse_config(
                {
                    "vehicles": [{"inner_loop": "paper", "params": {"SIM_Z_ACC_I": k_i}}],
                    "zenoh": {"enabled": False},
                }
            ),
            network=False,
        )
        _take_off(w)
        zs[k_i] = _run(w, 10.0)
        assert abs(w.vehicles[0].vehicle.pos_ctrl.integral_m_s2) < 1e-6
    assert max(abs(a - b) for a, b in zip(zs[0.0], zs[2.0], strict=True)) < 1e-6


def test_without_the_integral_the_hold_is_off_its_target():
    """SIM_Z_ACC_I = 0 (eq. 5 alone): with 13 % too little thrust the take-off never reaches
    the altitude; with 15 % too much the vehicle climbs through it."""
    for scale in (0.87, 1.15):
        w = _world("px4", scale, {"SIM_Z_ACC_I": 0.0})
        _take_off(w)
        zs = _run(w, 20.0)
        assert abs(zs[-1] - TAKEOFF_ALT_M) > 0.3, f"scale {scale}: z = {zs[-1]:.2f} m"


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_land_with_surplus_thrust_lands_and_disarms(flavour):
    w = _world(flavour, 1.15)
    _take_off(w)
    _run(w, 10.0)
    ap = w.vehicles[0].autopilot
    assert ap.set_mode(ap.LAND_MODE)[0]
    _run(w, 15.0)
    assert ap.landed and not ap.armed and not ap.crashed


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_land_entered_at_speed_puts_down_at_the_braking_stop_point(flavour):
    """LAND entered at 2 m/s: the vehicle brakes and lands where braking at the position
    controller's acceleration bound stops it (v²/2a ahead), as PX4 and ArduCopter land at the
    stop point; not back where LAND began."""
    w = _world(flavour, 1.0)
    _take_off(w)
    _run(w, 10.0)
    wv = w.vehicles[0]
    ap, veh = wv.autopilot, wv.vehicle
    veh.push(impulse_n_s=[2.0 * veh.af.mass_kg, 0.0, 0.0])
    w.step()
    x0_m, v0_m_s = float(veh.state.p_m[0]), float(veh.state.v_m_s[0])
    assert ap.set_mode(ap.LAND_MODE)[0]
    _run(w, 15.0)
    g = veh.pos_ctrl.gains
    stop_x_m = x0_m + v0_m_s * v0_m_s / (2.0 * g.k_t[0] * g.a_xy)
    assert ap.landed and not ap.crashed
    assert veh.state.p_m[0] == pytest.approx(stop_x_m, abs=0.25), (x0_m, v0_m_s, veh.state.p_m)


def _controller(t: list[float], frozen: list[bool]) -> AutopilotPositionControl:
    inner = PositionController(PositionGains(), 1.0, max_thrust_n=20.0)
    return AutopilotPositionControl(inner, clock=lambda: t[0], frozen=lambda: frozen[0], k_i=lambda: 2.0)


def test_integrator_learns_a_thrust_deficit_frozen_bounded_and_skips_gaps():
    """A point mass whose true thrust is 80 % of the commanded: the integrator converges to
    g (1/0.8 − 1); frozen it does not move; a gap is not integrated; it stays within ±0.5 g."""
    t, frozen = [0.0], [False]
    c = _controller(t, frozen)
    g = 9.80665
    z, vz, dt = 1.0, 0.0, 0.01
    for k in range(1000):  # 10 s of hold at 1 m
        t[0] = k * dt
        fz = c.force_xyz((0.0, 0.0, z), (0.0, 0.0, vz), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))[2]
        vz += (0.8 * fz - g) * dt
        z += vz * dt
    assert c.integral_m_s2 == pytest.approx(g * (1 / 0.8 - 1), rel=0.02)
    assert z == pytest.approx(1.0, abs=0.01)
    held = c.integral_m_s2
    frozen[0] = True
    for _ in range(10):
        t[0] += dt
        c.force_xyz((0.0, 0.0, z), (0.0, 0.0, vz + 5.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert c.integral_m_s2 == held
    frozen[0] = False
    t[0] += 1.0  # a gap: not integrated over
    c.force_xyz((0.0, 0.0, z), (0.0, 0.0, vz - 50.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert c.integral_m_s2 == held
    for _ in range(500):  # the vehicle does not respond at all: bounded
        t[0] += dt
        c.force_xyz((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert c.integral_m_s2 == pytest.approx(I_MAX_G * g)
    t[0] += dt
    c.force_xyz((0.0, 0.0, 0.0), (0.0, 0.0, math.nan), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    assert c.integral_m_s2 == pytest.approx(I_MAX_G * g)
