"""The vision estimate (``estimate: vision``) from outside, through real MAVSDK against the
simulator (a child process): vision poses forwarded with MAVSDK's mocap plugin, as the daemon
forwards them, become the position MAVSDK's telemetry reports, also where they differ from the
truth; the EKF's vision delay is a parameter (EKF2_EV_DELAY)."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port
from tests.test_sim_mavsdk import Link, wait_for

pytestmark = pytest.mark.fullstack

#: the vehicle's true position: ENU (3, 0, 0) = NED north 0, east 3, on the ground
TRUTH_NED = (0.0, 3.0, 0.0)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote, local = free_udp_port(), free_udp_port()
    cfg = {
        "vehicles": [
            {
                "flavour": "px4",
                "estimate": "vision",
                "start_enu_m": [3.0, 0.0, 0.0],
                "mavlink_port": remote,
                "mavlink_local_port": local,
            }
        ],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
        "mocap": {"enabled": False},
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_estimate")).start()
    p.remote_port = remote
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


async def _forward(mocap, ned, duration_s: float, rate_hz: float = 40.0) -> None:
    """VISION_POSITION_ESTIMATE at ``ned`` (m) for ``duration_s``, as flightd's AutopilotLink sends it."""
    from mavsdk.plugins.mocap import AngleBody, Covariance, PositionBody, VisionPositionEstimate

    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        est = VisionPositionEstimate(
            time_usec=int(time.time() * 1e6),
            position_body=PositionBody(*ned),
            angle_body=AngleBody(0.0, 0.0, math.radians(90.0)),
            pose_covariance=Covariance([math.nan]),
        )
        mocap.set_vision_position_estimate(est)
        await asyncio.sleep(1.0 / rate_hz)


async def _check(port: int) -> None:
    from mavsdk.plugins.mocap import Mocap

    link = await Link().open(port)
    try:
        mocap = Mocap(link.system._system)
        await link.param.set_param_float("EKF2_EV_DELAY", 20.0)
        assert await link.param.get_param_float("EKF2_EV_DELAY") == pytest.approx(20.0)

        def ned():
            p = link.tel.position_velocity_ned().position
            return p.north_m, p.east_m, p.down_m

        def at(pose):
            p = ned()
            return p if max(abs(a - b) for a, b in zip(p, pose, strict=True)) < 0.01 else None

        for pose in ((0.4, 3.0, 0.0), (0.9, 2.6, -0.1)):
            task = asyncio.ensure_future(_forward(mocap, pose, 3.0))
            try:
                got = await wait_for(
                    lambda pose=pose: at(pose), 2.5, f"telemetry at the forwarded pose {pose}"
                )
            finally:
                await task
            # the truth did not move (disarmed on the ground): the estimate is the vision's
            assert math.dist(got, TRUTH_NED) > 0.3
        assert link.tel.armed() is False
    finally:
        link.close()


def test_telemetry_follows_forwarded_poses_not_the_truth(sim):
    asyncio.run(_check(sim.remote_port))
