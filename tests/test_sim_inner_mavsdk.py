"""The autopilots' own inner loops from outside, through real MAVSDK against the simulator (a
child process): a 20° roll step settles in the time the angle gain implies, a yaw step obeys
the yaw rate limit, and a gain set over the MAVLink parameter protocol changes the response.
One simulator for the module: a PX4 vehicle with ``inner_loop: px4`` and an ArduPilot vehicle
with ``inner_loop: ardupilot`` (GUID_OPTIONS 8: raw thrust), both the 1 kg preset."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port
from tests.test_sim_mavsdk import Link, settle_altitude, wait_for

pytestmark = pytest.mark.fullstack

PX4, AP = 0, 1


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote = [free_udp_port() for _ in range(2)]
    local = [free_udp_port() for _ in range(2)]
    vehicles = [
        {
            "flavour": "px4",
            "inner_loop": "px4",
            "airframe": {"preset": "default-1kg"},
            "start_enu_m": [0.0, 0.0, 0.0],
            "mavlink_port": remote[PX4],
            "mavlink_local_port": local[PX4],
        },
        {
            "flavour": "ardupilot",
            "inner_loop": "ardupilot",
            "airframe": {"preset": "default-1kg"},
            "params": {"GUID_OPTIONS": 8},
            "start_enu_m": [20.0, 0.0, 0.0],
            "mavlink_port": remote[AP],
            "mavlink_local_port": local[AP],
        },
    ]
    cfg = {
        "vehicles": vehicles,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
        "mocap": {"enabled": False},
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_inner")).start()
    p.remote_ports = remote
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


async def _record(link: Link, duration_s: float) -> list[tuple[float, float, float, float]]:
    """(sim time [s], roll, yaw [deg], yaw rate [deg/s]) samples for ``duration_s`` of wall time,
    one per ATTITUDE message (stamped by the vehicle's boot clock)."""
    out: list[tuple[float, float, float, float]] = []
    last = None
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        e = link.tel.attitude_euler()
        if e.timestamp_us != last:
            last = e.timestamp_us
            w = link.tel.attitude_angular_velocity_body()
            out.append((e.timestamp_us * 1e-6, e.roll_deg, e.yaw_deg, math.degrees(w.yaw_rad_s)))
        await asyncio.sleep(0.005)
    return out


def _settle_time_s(samples, t0_s: float, target_deg: float, band_deg: float) -> float:
    """Time after ``t0_s`` of the last sample outside ``target ± band`` (roll)."""
    late = [t for t, r, _, _ in samples if abs(r - target_deg) > band_deg]
    assert samples and samples[-1][0] - t0_s > 1.0, "too few samples"
    return (max(late) - t0_s) if late else 0.0


async def _roll_step(link: Link, attitude_cls, hover: float, roll_deg: float) -> float:
    """Hover at 3 m, then a roll step: returns its 1° settling time [s]."""
    await settle_altitude(link, attitude_cls, hover, 3.0)
    t0 = link.tel.attitude_euler().timestamp_us * 1e-6
    await link.offboard.set_attitude(
        attitude_cls(roll_deg, 0.0, 0.0, hover / math.cos(math.radians(roll_deg)))
    )
    samples = await _record(link, 2.5)
    await link.offboard.set_attitude(attitude_cls(0.0, 0.0, 0.0, hover))
    return _settle_time_s(samples, t0, roll_deg, 1.0)


async def _yaw_step(link: Link, attitude_cls, hover: float, yaw_deg: float, duration_s: float):
    await settle_altitude(link, attitude_cls, hover, 3.0)
    await link.offboard.set_attitude(attitude_cls(0.0, 0.0, yaw_deg, hover))
    return await _record(link, duration_s)


async def _fly(port: int, flavour: str) -> None:
    from mavsdk.asyncio.plugins.offboard import Attitude

    link = await Link().open(port)
    gain = "MC_ROLL_P" if flavour == "px4" else "ATC_ANG_RLL_P"
    rate_max = "MC_YAWRATE_MAX" if flavour == "px4" else "ATC_RATE_Y_MAX"
    hover_param = "MPC_THR_HOVER" if flavour == "px4" else "MOT_THST_HOVER"
    try:
        p_default = await link.param.get_param_float(gain)
        assert p_default == pytest.approx(6.5 if flavour == "px4" else 4.5)
        hover = await link.param.get_param_float(hover_param)
        await wait_for(lambda: link.tel.health().is_armable, 10.0, "is_armable")
        await link.action.arm()
        await wait_for(lambda: link.tel.armed(), 5.0, "armed")
        await link.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover + 0.1))
        await link.offboard.start()
        await wait_for(lambda: link.mode() == "OFFBOARD", 5.0, "offboard mode")

        fast = await _roll_step(link, Attitude, hover, 20.0)
        # an angle P loop settles to 1/20 of a step in about 3 time constants (1 / P); the
        # rate loop, the motors and (ArduPilot) input shaping add a few tenths of a second
        implied = 3.0 / p_default + (0.3 if flavour == "px4" else 0.6)
        assert fast < implied, f"{flavour}: 20° roll step settled in {fast:.2f} s > {implied:.2f} s"

        await link.param.set_param_float(gain, p_default / 3.0)
        assert await link.param.get_param_float(gain) == pytest.approx(p_default / 3.0)
        slow = await _roll_step(link, Attitude, hover, 20.0)
        # ArduPilot's input shaping (ATC_INPUT_TC) carries part of the response, so its angle P
        # moves the settling time less than PX4's
        factor = 1.5 if flavour == "px4" else 1.25
        assert slow > factor * fast, f"{flavour}: {gain} / 3 settled in {slow:.2f} s vs {fast:.2f} s"
        await link.param.set_param_float(gain, p_default)

        limit_deg_s = 40.0
        await link.param.set_param_float(rate_max, limit_deg_s)
        samples = await _yaw_step(link, Attitude, hover, 90.0, 90.0 / limit_deg_s + 4.0)
        rates = [abs(r) for _, _, _, r in samples]
        peak = max(rates)
        # PX4 limits the rate setpoint (the rate loop may overshoot it briefly); ArduPilot limits
        # the shaped target's rate and, separately, the angle correction added to it
        peak_max = 1.2 * limit_deg_s if flavour == "px4" else 2.0 * limit_deg_s
        assert peak <= peak_max, f"{flavour}: yaw rate {peak:.1f} deg/s over {peak_max:.0f} deg/s"
        turning = sorted(r for r in rates if r > 0.5 * limit_deg_s)
        sustained = turning[len(turning) // 2]
        rel = 0.1 if flavour == "px4" else 0.15
        assert sustained == pytest.approx(limit_deg_s, rel=rel), f"{flavour}: turned at {sustained:.1f} deg/s"
        t_85 = next(t for t, _, y, _ in samples if y > 85.0) - samples[0][0]
        assert t_85 > 0.8 * 85.0 / limit_deg_s, f"{flavour}: 85 deg of yaw in {t_85:.2f} s"
        assert abs(samples[-1][2] - 90.0) < 5.0, f"{flavour}: yaw ended at {samples[-1][2]:.1f} deg"

        await link.offboard.set_attitude(Attitude(0.0, 0.0, 90.0, hover))
        await link.offboard.stop()
        await link.action.land()
        await wait_for(lambda: not link.tel.armed(), 60.0, "disarm after landing")
    finally:
        link.close()


def test_px4_inner_loop_over_mavsdk(sim):
    asyncio.run(_fly(sim.remote_ports[PX4], "px4"))


def test_ardupilot_inner_loop_over_mavsdk(sim):
    asyncio.run(_fly(sim.remote_ports[AP], "ardupilot"))
