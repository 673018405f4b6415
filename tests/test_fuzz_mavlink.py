"""Fuzzing the simulator's MAVLink input (sim/mavlink_endpoint.py and the autopilot's handlers).

In process (the endpoint's parser and the autopilot's dispatch, no socket traffic): hostile
frames whose effect on the counters is known are counted exactly; frames with a correct CRC and
random fields never raise in a handler, never arm or move the vehicle; a NaN or out-of-range
attitude target in flight is refused and the last valid one is flown.

Full stack (a simulator process, datagrams over UDP on loopback): the same, plus the vehicle
keeps answering with heartbeats and still obeys a valid client afterwards.
"""

from __future__ import annotations

import json
import math
import random
import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from sim.autopilot.base import FORCE_MAGIC
from sim.cli import SimProcess
from sim.config import parse_config
from sim.mavlink_endpoint import BAD_FRAME_REASONS, MavlinkEndpoint
from sim.world import World
from tests.fuzzing import MavlinkCampaign, mavlink_frame
from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config
from tests.test_sim_pymavlink import MavClient

CLIENT = ("127.0.0.1", 45999)  # a sender address for in-process datagrams (nothing is sent to it)


def _world(flavour: str):
    cfg = parse_config(
        {"vehicles": [{"flavour": flavour}], "zenoh": {"enabled": False}, "mocap": {"enabled": False}}
    )
    world = World(cfg, network=False)
    world.open()
    ap = world.vehicles[0].autopilot
    # a real endpoint (bound on loopback) whose parser and dispatch are fed directly
    ep = MavlinkEndpoint(1, free_udp_port(), on_message=ap.handle)
    return world, ap, ep


def _feed(ep: MavlinkEndpoint, datagrams) -> None:
    for d in datagrams:
        ep.counters["datagrams_in"] += 1
        ep._handle_datagram(d, CLIENT)


def _check_expected(campaign: MavlinkCampaign, link: dict, counters: dict, base_link=None, base=None):
    for (where, name), n in campaign.expected.items():
        got = (link if where == "link" else counters)[name]
        before = ((base_link if where == "link" else base) or {}).get(name, 0)
        assert got - before == n, f"{where}.{name}: {got - before} counted, {n} sent"


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_every_hostile_frame_is_counted_by_reason(flavour):
    world, ap, ep = _world(flavour)
    try:
        c = MavlinkCampaign(random.Random(11))
        _feed(ep, c.exact(60))
        _check_expected(c, ep.counters, ap.counters)
        assert ep.counters["bad_frames"] == sum(ep.counters[r] for r in BAD_FRAME_REASONS)
        assert ep.counters["handler_errors"] == 0
        assert ap.counters["setpoints"] == 0 and ap.sp is None
        assert not ap.armed, "a corrupted arm command was obeyed"
    finally:
        ep.close()
        world.close()


def test_unknown_message_ids_do_not_make_a_sender_a_destination():
    """A frame of an unknown id cannot be checked (no CRC seed): its sender gets no telemetry
    until it sends a frame that can."""
    world, _, ep = _world("px4")
    try:
        _feed(ep, [mavlink_frame(300_000 + k, bytes([k, 2, 3])) for k in range(5)])
        assert ep.counters["unknown_messages"] == 5
        assert CLIENT not in ep.destinations
        enc = mav.MAVLink(None, srcSystem=250, srcComponent=1)
        _feed(ep, [mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(enc)])
        assert CLIENT in ep.destinations
    finally:
        ep.close()
        world.close()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_garbage_fields_never_raise_arm_or_move_the_vehicle(flavour):
    world, ap, ep = _world(flavour)
    try:
        c = MavlinkCampaign(random.Random(12))
        frames = c.garbage(3000)
        for i in range(0, len(frames), 20):
            _feed(ep, frames[i : i + 20])
            world.step()
        s = world.vehicles[0].vehicle.state
        assert ep.counters["handler_errors"] == 0
        assert np.all(np.isfinite(s.p_m)) and np.all(np.isfinite(s.q))
        assert not ap.armed and ap.landed
        assert np.linalg.norm(s.p_m - ap.home_enu_m) < 0.01
        # what was refused is counted: every parsed message went somewhere
        assert ep.counters["messages_in"] > 2000
        refused = sum(
            ap.counters[k]
            for k in ("nan_setpoints", "invalid_setpoints", "vision_rejected", "bad_fields", "not_for_us")
        )
        assert refused > 500 and ap.counters["commands"] > 500
    finally:
        ep.close()
        world.close()


def test_nan_attitude_target_in_flight_is_refused_not_integrated():
    """Flying PX4 offboard on a valid level hover target, a burst of NaN / out-of-range targets
    changes nothing: the last valid target stays the one flown and the vehicle stays level."""
    world, ap, ep = _world("px4")
    enc = mav.MAVLink(None, srcSystem=250, srcComponent=1)
    hover = float(ap.params["MPC_THR_HOVER"])

    def target(q, thrust, mask=7, rates=(0.0, 0.0, 0.0)):
        return mav.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), *rates, thrust).pack(enc)

    def run(seconds, extra=()):
        end = world.t_s + seconds
        k = 0
        while world.t_s < end:
            if k % 10 == 0:
                _feed(ep, [target([1, 0, 0, 0], min(1.0, hover * 1.1))] if not extra else list(extra))
            world.step()
            k += 1

    try:
        run(0.2)
        arm = mav.MAVLink_command_long_message(1, 1, 400, 0, 1, FORCE_MAGIC, 0, 0, 0, 0, 0).pack(enc)
        offboard = mav.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(enc)
        _feed(ep, [arm, offboard])
        assert ap.armed and ap.mode == "OFFBOARD"
        run(1.5)
        assert not ap.landed
        valid = ap.sp
        n_valid = ap.counters["setpoints"]
        garbage = [
            target([math.nan, 0, 0, 0], 0.5),
            target([1, 0, 0, 0], math.nan),
            target([1, 0, 0, 0], 7.0),
            target([3, 0, 0, 0], 0.5),
            target([1, 0, 0, 0], 0.5, mask=128, rates=(1e4, 0, 0)),
            target([1, 0, 0, 0], 0.5, mask=128, rates=(math.inf, 0, 0)),
        ]
        run(0.1, garbage)  # shorter than the offboard-loss timeout: only the targets are tested
        assert ap.sp is valid, "a refused target replaced the flown one"
        assert ap.counters["setpoints"] == n_valid
        assert ap.counters["nan_setpoints"] >= 3 and ap.counters["invalid_setpoints"] >= 3
        s = world.vehicles[0].vehicle.state
        assert np.all(np.isfinite(s.q)) and world.vehicles[0].vehicle.tilt_deg < 5.0
        assert ep.counters["handler_errors"] == 0
    finally:
        ep.close()
        world.close()


# --- full stack ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote = [free_udp_port(), free_udp_port()]
    local = [free_udp_port(), free_udp_port()]
    zport = free_tcp_port()
    cfg = {
        "vehicles": [
            {"flavour": "px4", "mavlink_port": remote[0], "mavlink_local_port": local[0]},
            {
                "flavour": "ardupilot",
                "start_enu_m": [3.0, 0.0, 0.0],
                "mavlink_port": remote[1],
                "mavlink_local_port": local[1],
            },
        ],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
        "mocap": {"enabled": False},
        "status": {"rate_hz": 10.0},
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_fuzz")).start()
    p.remote, p.local, p.zenoh_port = remote, local, zport
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


def send_paced(raw, dest, datagrams, status_of, client, chunk: int = 40) -> None:
    """Send in chunks the socket buffer holds (so the kernel drops none and counts are exact),
    each after the simulator counted the previous one."""
    base = status_of()["link"]["datagrams_in"]
    for i in range(0, len(datagrams), chunk):
        for d in datagrams[i : i + chunk]:
            raw.sendto(d, dest)
        n = base + min(i + chunk, len(datagrams))
        client.wait(lambda c, n=n: status_of()["link"]["datagrams_in"] >= n, 10.0, "delivery")


@pytest.mark.fullstack
@pytest.mark.parametrize("index", [0, 1], ids=["px4", "ardupilot"])
def test_simulator_survives_mavlink_fuzz_over_udp(sim, index):
    from flightd.io.bus import Bus

    sysid = index + 1
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client = MavClient(f"udpin:127.0.0.1:{sim.remote[index]}", target=sysid)
    try:
        with Bus.open(zenoh_peer_config(None, [sim.zenoh_port])) as bus:
            status = bus.subscribe_latest("sim/status")

            def vehicle():
                s = status.latest()
                return None if s is None else json.loads(s[1])["vehicles"][index]

            client.wait(
                lambda c: vehicle() is not None and "HEARTBEAT" in c.latest, 15.0, "status, heartbeat"
            )
            c = MavlinkCampaign(random.Random(20 + index), target=sysid)
            dest = ("127.0.0.1", sim.local[index])

            def settled(n_datagrams):
                # the status after the simulator counted every datagram (a later snapshot than
                # the one that showed the last delivery, so every handler has run)
                first = client.wait(
                    lambda c_: (v := vehicle())["link"]["datagrams_in"] >= n_datagrams and v, 10.0, "delivery"
                )
                return client.wait(lambda c_: (v := vehicle()) is not first and v, 3.0, "a later status")

            before = vehicle()
            exact = c.exact(25)
            send_paced(raw, dest, exact, vehicle, client)
            mid = settled(before["link"]["datagrams_in"] + len(exact))
            _check_expected(c, mid["link"], mid["counters"], before["link"], before["counters"])
            start = vehicle()
            send_paced(raw, dest, c.garbage(400), vehicle, client)
            v = settled(start["link"]["datagrams_in"] + 400)
            assert v["link"]["handler_errors"] == 0
            assert v["link"]["bad_frames"] == sum(v["link"][r] for r in BAD_FRAME_REASONS)
            assert not v["armed"] and v["landed"] and not v["crashed"]
            assert all(math.isfinite(x) for x in v["p_enu_m"])
            assert math.dist(v["p_enu_m"], before["p_enu_m"]) < 0.01
            # still alive and answering: heartbeats keep coming, a valid client is obeyed
            n_hb = client.counts.get("HEARTBEAT", 0)
            client.pump(2.2)
            assert client.counts["HEARTBEAT"] - n_hb >= 2
            assert client.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == (
                mav.MAV_RESULT_ACCEPTED
            )
            assert sim.alive()
    finally:
        raw.close()
        client.close()
