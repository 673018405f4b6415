"""The simulated autopilots' own position modes (TAKEOFF → HOLD / GUIDED hold, LAND) on a vehicle
whose true hover thrust is not the nominal one: the vertical integrator
(sim/position_control.py) holds the altitude, and without it (PX4 MPC_Z_VEL_I_ACC = 0) the mode
holds off its target. Lockstep worlds without sockets; plus the integrator on its own."""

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


def test_without_the_integral_the_hold_is_off_its_target():
    """PX4 with MPC_Z_VEL_I_ACC = 0 (eq. 5 alone): with 13 % too little thrust the take-off
    never reaches the altitude; with 15 % too much the vehicle climbs through it."""
    for scale in (0.87, 1.15):
        w = _world("px4", scale, {"MPC_Z_VEL_I_ACC": 0.0})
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


def _controller(t: list[float], frozen: list[bool]) -> AutopilotPositionControl:
    inner = PositionController(PositionGains(), 1.0, max_thrust_n=20.0)
    return AutopilotPositionControl(inner, clock=lambda: t[0], frozen=lambda: frozen[0], k_i=lambda: 2.0)


def test_integrator_frozen_bounded_and_skips_gaps():
    t, frozen = [0.0], [False]
    c = _controller(t, frozen)
    p, v, z = (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    f0 = c.inner.force_xyz(p, v, (0.0, 0.0, 2.0), z)
    for k in range(101):  # 1 s, 1 m below the reference: I grows by k_i (k_t k_a) e dt
        t[0] = 0.01 * k
        c.force_xyz(p, v, (0.0, 0.0, 2.0), z)
    assert c.integral_m_s2 == pytest.approx(2.0 * 2.0 * 1.0 * 1.0, rel=1e-9)
    assert c.force_xyz(p, v, (0.0, 0.0, 2.0), z)[2] == pytest.approx(f0[2] + 4.0)
    frozen[0] = True
    t[0] += 0.01
    c.force_xyz(p, v, (0.0, 0.0, 2.0), z)
    assert c.integral_m_s2 == pytest.approx(4.0)
    frozen[0] = False
    t[0] += 1.0  # a gap: not integrated over
    c.force_xyz(p, v, (0.0, 0.0, 2.0), z)
    assert c.integral_m_s2 == pytest.approx(4.0)
    for _ in range(1000):
        t[0] += 0.01
        c.force_xyz(p, v, (0.0, 0.0, 2.0), z)
    assert c.integral_m_s2 == pytest.approx(I_MAX_G * 9.80665)
    t[0] += 0.01
    c.force_xyz(p, v, (0.0, 0.0, 2.0), (math.nan, math.nan, math.nan))
    assert c.integral_m_s2 == pytest.approx(I_MAX_G * 9.80665)
