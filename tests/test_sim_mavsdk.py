"""Real MAVSDK 4 against the simulator (a child process): both flavours connect, arm, fly
attitude offboard; the frame conventions are proven end to end; refusals come back DENIED with
a status text. One simulator for the module, one vehicle per test."""

from __future__ import annotations

import asyncio
import math
import threading
import time

import pytest

from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port

pytestmark = pytest.mark.fullstack

# vehicle index -> purpose
HOVER, AP, TILTED, NO_ESTIMATE, TAKEOFF, POSITION = range(6)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote = [free_udp_port() for _ in range(6)]
    local = [free_udp_port() for _ in range(6)]
    vehicles = []
    for i in range(6):
        v = {
            "flavour": "ardupilot" if i == AP else "px4",
            "start_enu_m": [3.0 * i, 0.0, 0.0],
            "mavlink_port": remote[i],
            "mavlink_local_port": local[i],
        }
        if i == TILTED:
            v["start_roll_deg"] = 40.0
        if i == NO_ESTIMATE:
            v["estimate"] = "vision"
        vehicles.append(v)
    cfg = {
        "vehicles": vehicles,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
        "mocap": {"enabled": False},
        "status": {"print_period_s": 5.0},
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_mavsdk")).start()
    p.remote_ports = remote
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


class Link:
    """One MAVSDK instance connected to one simulated vehicle (sync plugins for reading)."""

    async def open(self, port: int, timeout_s: float = 20.0) -> Link:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        cfg.system_id = 245
        self.mavsdk = Mavsdk(cfg)
        await self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await self.mavsdk.first_autopilot(timeout_s=timeout_s)
        assert system is not None, f"no autopilot on udpin://127.0.0.1:{port}"
        self.system = system
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.param = ParamAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.tel = self.telemetry._plugin  # synchronous getters: microseconds, no thread pool
        self.texts: list[str] = []
        self._lock = threading.Lock()

        def on_text(st, *_):
            with self._lock:
                self.texts.append(st.text)

        self._text_handle = self.tel.subscribe_status_text(on_text)
        return self

    def close(self) -> None:
        self.mavsdk.destroy()

    def texts_matching(self, word: str) -> list[str]:
        with self._lock:
            return [t for t in self.texts if word.lower() in t.lower()]

    def up_m(self) -> float:
        return -self.tel.position_velocity_ned().position.down_m

    def velocity_ned(self) -> tuple[float, float, float]:
        v = self.tel.position_velocity_ned().velocity
        return v.north_m_s, v.east_m_s, v.down_m_s

    def mode(self) -> str:
        return self.tel.flight_mode().name


async def wait_for(pred, timeout_s: float, what: str, interval_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(interval_s)


async def settle_altitude(
    link: Link, attitude_cls, hover: float, target_up_m: float, timeout_s: float = 40.0
):
    """The test's own altitude loop (PD on thrust) until the vehicle is still at ``target_up_m``."""
    still_since = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        z = link.up_m()
        vz = -link.velocity_ned()[2]
        thrust = min(0.75, max(0.3, hover + 0.08 * (target_up_m - z) - 0.12 * vz))
        await link.offboard.set_attitude(attitude_cls(0.0, 0.0, 0.0, thrust))
        if abs(z - target_up_m) < 0.05 and abs(vz) < 0.02:
            still_since = still_since or time.monotonic()
            if time.monotonic() - still_since > 1.0:
                return
        else:
            still_since = None
        await asyncio.sleep(0.05)
    raise AssertionError(f"altitude did not settle at {target_up_m} m (z={link.up_m():.2f})")


async def hold_constant_thrust(link: Link, attitude_cls, thrust: float, duration_s: float) -> float:
    """Constant thrust, level, yaw 0 for ``duration_s``; returns the max altitude excursion [m]."""
    await link.offboard.set_attitude(attitude_cls(0.0, 0.0, 0.0, thrust))
    z0 = link.up_m()
    worst = 0.0
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        worst = max(worst, abs(link.up_m() - z0))
        await asyncio.sleep(0.05)
    return worst


async def _px4_hover_and_frames(port: int) -> None:
    from mavsdk.asyncio.plugins.offboard import Attitude

    link = await Link().open(port)
    try:
        await wait_for(lambda: link.tel.health().is_armable, 10.0, "is_armable")
        hover = await link.param.get_param_float("MPC_THR_HOVER")
        assert 0.45 < hover < 0.53, hover
        await link.action.arm()
        await wait_for(lambda: link.tel.armed(), 5.0, "armed")
        await link.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover + 0.1))
        await link.offboard.start()
        await wait_for(lambda: link.mode() == "OFFBOARD", 5.0, "OFFBOARD in the heartbeat")
        assert await link.offboard.is_active()

        await settle_altitude(link, Attitude, hover, 2.0)
        worst = await hold_constant_thrust(link, Attitude, hover, 10.0)
        assert worst < 0.2, f"hover thrust {hover} let altitude wander {worst:.3f} m in 10 s"
        assert link.mode() == "OFFBOARD"

        # nose down (negative pitch in NED/FRD), yaw 0 = north: must accelerate north (+x NED)
        tilt = 10.0
        t_tilt = hover / math.cos(math.radians(tilt))
        n0, e0, _ = link.velocity_ned()
        await link.offboard.set_attitude(Attitude(0.0, -tilt, 0.0, t_tilt))
        await asyncio.sleep(1.0)
        n1, e1, _ = link.velocity_ned()
        dn, de = n1 - n0, e1 - e0
        assert dn > 0.8, f"nose-down pitch gave north velocity change {dn:.2f} m/s"
        assert abs(de) < 0.3 * dn, f"nose-down pitch also moved east by {de:.2f} m/s"
        euler = link.tel.attitude_euler()
        assert euler.pitch_deg == pytest.approx(-tilt, abs=2.0)
        assert abs(euler.yaw_deg) < 3.0

        # right roll (positive roll in NED/FRD): must accelerate east (+y NED)
        await link.offboard.set_attitude(Attitude(tilt, 0.0, 0.0, t_tilt))
        # measured from the moment the roll is reached (the pitch before is being undone)
        await wait_for(
            lambda: (
                abs(link.tel.attitude_euler().roll_deg - tilt) < 1.0
                and abs(link.tel.attitude_euler().pitch_deg) < 1.0
            ),
            3.0,
            f"roll {tilt} deg, level in pitch",
            interval_s=0.01,
        )
        n0, e0, _ = link.velocity_ned()
        await asyncio.sleep(1.0)
        n1, e1, _ = link.velocity_ned()
        dn, de = n1 - n0, e1 - e0
        assert de > 0.8, f"right roll gave east velocity change {de:.2f} m/s"
        assert abs(dn) < 0.3 * de, f"right roll also changed north velocity by {dn:.2f} m/s"
        assert link.tel.attitude_euler().roll_deg == pytest.approx(tilt, abs=2.0)

        # leave offboard: PX4 goes to HOLD (brakes on its own position controller), then land
        await link.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover))
        await link.offboard.stop()
        await wait_for(lambda: link.mode() == "HOLD", 5.0, "HOLD after offboard.stop")
        await link.action.land()
        await wait_for(lambda: not link.tel.armed(), 40.0, "disarm after landing")
        assert link.texts_matching("Disarmed after landing")
    finally:
        link.close()


def test_px4_offboard_hover_holds_altitude_and_frames_are_ned_frd(sim):
    asyncio.run(_px4_hover_and_frames(sim.remote_ports[HOVER]))


async def _ardupilot(port: int) -> None:
    from mavsdk.asyncio.plugins.offboard import Attitude

    link = await Link().open(port)
    try:
        assert link.mode() in ("MANUAL", "STABILIZED", "UNKNOWN")  # STABILIZE at boot
        assert await link.param.get_param_int("GUID_OPTIONS") == 0
        await wait_for(lambda: link.tel.health().is_armable, 10.0, "is_armable")
        await link.action.arm()
        await wait_for(lambda: link.tel.armed(), 5.0, "armed")
        # climb-rate semantics: 0.8 climbs, 0.5 holds altitude (ArduPilot without GUID_OPTIONS bit 3)
        await link.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.8))
        await link.offboard.start()
        await wait_for(lambda: link.mode() == "OFFBOARD", 5.0, "GUIDED (MAVSDK shows OFFBOARD)")
        await wait_for(lambda: link.up_m() > 1.5, 10.0, "climb with thrust 0.8")
        await link.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
        await wait_for(lambda: abs(link.velocity_ned()[2]) < 0.05, 5.0, "climb rate 0 at thrust 0.5")
        worst = await hold_constant_thrust(link, Attitude, 0.5, 5.0)
        assert worst < 0.2, f"thrust 0.5 (climb rate 0) let altitude wander {worst:.3f} m"

        # GUID_OPTIONS bit 3 through the param protocol: thrust is now raw thrust, as PX4's
        await link.param.set_param_int("GUID_OPTIONS", 8)
        assert await link.param.get_param_int("GUID_OPTIONS") == 8
        hover = await link.param.get_param_float("MOT_THST_HOVER")
        await settle_altitude(link, Attitude, hover, 2.5)
        worst = await hold_constant_thrust(link, Attitude, hover, 10.0)
        assert worst < 0.2, f"hover thrust {hover} let altitude wander {worst:.3f} m in 10 s"
        await link.offboard.stop()
        await wait_for(lambda: link.tel.flight_mode().name != "OFFBOARD", 5.0, "BRAKE after offboard.stop")
        await link.action.land()
        await wait_for(lambda: not link.tel.armed(), 40.0, "disarm after LAND")
    finally:
        link.close()


def test_ardupilot_guided_climb_rate_and_guid_options_thrust(sim):
    asyncio.run(_ardupilot(sim.remote_ports[AP]))


async def _refused(port: int, reason: str) -> None:
    from mavsdk.asyncio.plugins.action import ActionError

    link = await Link().open(port)
    try:
        await asyncio.sleep(0.5)  # a SYS_STATUS or two
        assert not link.tel.health().is_armable
        with pytest.raises(ActionError) as e:
            await link.action.arm()
        assert e.value.result.name == "COMMAND_DENIED"
        await wait_for(lambda: link.texts_matching(reason), 3.0, f"a status text saying {reason!r}")
        assert not link.tel.armed()
    finally:
        link.close()


def test_arming_refused_while_tilted(sim):
    asyncio.run(_refused(sim.remote_ports[TILTED], "tilted"))


def test_arming_refused_without_position_estimate(sim):
    asyncio.run(_refused(sim.remote_ports[NO_ESTIMATE], "no position estimate"))


async def _offboard_without_setpoint(port: int) -> None:
    from mavsdk.asyncio.plugins.offboard import OffboardError

    link = await Link().open(port)
    try:
        with pytest.raises(OffboardError) as e:
            await link.offboard.start()
        assert e.value.result.name == "NO_SETPOINT_SET"
        assert link.mode() != "OFFBOARD"
    finally:
        link.close()


def test_offboard_start_without_setpoints_is_refused(sim):
    asyncio.run(_offboard_without_setpoint(sim.remote_ports[NO_ESTIMATE]))


async def _takeoff_land(port: int) -> None:
    link = await Link().open(port)
    try:
        await link.action.set_takeoff_altitude(3.0)
        assert await link.action.get_takeoff_altitude() == pytest.approx(3.0)
        await wait_for(lambda: link.tel.health().is_armable, 10.0, "is_armable")
        await link.action.arm()
        await link.action.takeoff()
        await wait_for(lambda: link.mode() == "HOLD" and link.up_m() > 2.8, 20.0, "takeoff to 3 m, then HOLD")
        await asyncio.sleep(2.0)
        assert link.up_m() == pytest.approx(3.0, abs=0.2)
        assert link.tel.in_air()
        await link.action.land()
        await wait_for(lambda: link.mode() == "LAND", 3.0, "LAND mode")
        await wait_for(lambda: link.tel.landed_state().name == "ON_GROUND", 30.0, "on ground")
        await wait_for(lambda: not link.tel.armed(), 10.0, "auto-disarm after landing")
    finally:
        link.close()


def test_px4_takeoff_and_land_commands(sim):
    asyncio.run(_takeoff_land(sim.remote_ports[TAKEOFF]))


async def _position_offboard(port: int, start_east_m: float) -> None:
    from mavsdk.asyncio.plugins.offboard import PositionNedYaw

    link = await Link().open(port)
    try:
        await wait_for(lambda: link.tel.health().is_armable, 10.0, "is_armable")
        await link.action.arm()
        await link.offboard.set_position_ned(PositionNedYaw(0.0, start_east_m, -2.0, 0.0))
        await link.offboard.start()
        await wait_for(lambda: link.mode() == "OFFBOARD", 5.0, "OFFBOARD")
        await wait_for(lambda: abs(link.up_m() - 2.0) < 0.1, 20.0, "climb to the 2 m position target")
        # 2 m north, 1 m east, facing east (NED yaw 90)
        await link.offboard.set_position_ned(PositionNedYaw(2.0, start_east_m + 1.0, -2.0, 90.0))

        def there():
            p = link.tel.position_velocity_ned().position
            return (
                math.hypot(p.north_m - 2.0, p.east_m - start_east_m - 1.0) < 0.1 and abs(p.down_m + 2.0) < 0.1
            )

        await wait_for(there, 20.0, "the position target")
        assert link.tel.attitude_euler().yaw_deg == pytest.approx(90.0, abs=3.0)
        await link.offboard.stop()
        await link.action.land()
        await wait_for(lambda: not link.tel.armed(), 40.0, "disarm after landing")
    finally:
        link.close()


def test_px4_position_offboard_setpoints(sim):
    asyncio.run(_position_offboard(sim.remote_ports[POSITION], 3.0 * POSITION))
