"""Hostile MAVLink input never crashes or stalls the simulator; NaN setpoints are ignored and
counted; the real-time loop keeps wall time."""

from __future__ import annotations

import json
import math
import random
import socket
import struct
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from sim.cli import SimProcess
from sim.config import parse_config
from sim.realtime import RealtimeLoop
from sim.world import World
from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config
from tests.test_sim_pymavlink import MavClient


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote, local, zport = free_udp_port(), free_udp_port(), free_tcp_port()
    cfg = {
        "vehicles": [{"mavlink_port": remote, "mavlink_local_port": local}],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
        "status": {"rate_hz": 5.0},
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_robust")).start()
    p.remote, p.local, p.zenoh_port = remote, local, zport
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


def _frame_v2(msgid: int, payload: bytes, seq: int = 0, sysid: int = 250) -> bytes:
    """A MAVLink 2 frame with an arbitrary message id (CRC bytes arbitrary too)."""
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, 1, msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + b"\x12\x34"


@pytest.mark.fullstack
def test_hostile_input_is_counted_and_never_stalls(sim):
    from flightd.io.bus import Bus

    enc = mav.MAVLink(None, srcSystem=250, srcComponent=1)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", sim.local)
    rng = random.Random(7)
    client = MavClient(f"udpin:127.0.0.1:{sim.remote}")
    try:
        with Bus.open(zenoh_peer_config(None, [sim.zenoh_port])) as bus:
            status = bus.subscribe_latest("sim/status")

            def st():
                s = status.latest()
                return None if s is None else json.loads(s[1])

            client.wait(lambda c: st() is not None and "HEARTBEAT" in c.latest, 10.0, "status and heartbeat")
            base = st()["vehicles"][0]["link"]["datagrams_in"]
            out: list[bytes] = []
            # 1. random garbage, truncated frames, corrupted CRCs (one of them an arm command)
            for _ in range(400):
                out.append(rng.randbytes(rng.randint(1, 280)))
            arm = mav.MAVLink_command_long_message(
                1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
            )
            good = arm.pack(enc)
            for k in range(50):
                corrupt = bytearray(good)
                corrupt[-1 - (k % 2)] ^= 0x5A
                out.append(bytes(corrupt))
                out.append(good[: 5 + k % 20])
            # 2. unknown message ids, well framed
            for k in range(50):
                out.append(_frame_v2(200_000 + k, rng.randbytes(20), seq=k))
            # 3. out-of-range fields in well-formed messages
            bad_msgs = [
                mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 5, 0, 0, 0, 0, 0, 0
                ),
                mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, math.nan, 0, 0, 0, 0, 0, 0
                ),
                mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 99, 0, 0, 0, 0, 0),
                mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, math.inf, 0, 0, 0, 0, 0
                ),
                mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, math.nan, 0, 0, 0, 0, 0
                ),
                mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 1e30, 0, 0, 0, 0, 0, 0
                ),
                mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, math.inf
                ),
                mav.MAVLink_command_long_message(
                    99, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                ),
                mav.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", math.nan, mav.MAV_PARAM_TYPE_REAL32),
                mav.MAVLink_param_set_message(1, 1, b"\xff\xfe\x00garbage", 1.0, mav.MAV_PARAM_TYPE_REAL32),
                mav.MAVLink_param_request_read_message(1, 1, b"", 30000),
                mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 7.0),
                mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, [3, 0, 0, 0], 0, 0, 0, 0.5),
                mav.MAVLink_set_attitude_target_message(0, 1, 1, 255, [1, 0, 0, 0], 0, 0, 0, 0.5),
                mav.MAVLink_vision_position_estimate_message(0, math.inf, 0, 0, 0, 0, 0),
                mav.MAVLink_set_mode_message(1, 1, 0x7FFFFFFF),
            ]
            for m in bad_msgs:
                out.append(m.pack(enc))
            # 4. NaN quaternions and NaN thrust: ignored, counted, reported once
            for k in range(50):
                q = [math.nan, 0, 0, 0] if k % 2 else [1, 0, 0, 0]
                thrust = 0.5 if k % 2 else math.nan
                out.append(mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, q, 0, 0, 0, thrust).pack(enc))

            # in chunks the socket buffer holds, so the kernel drops none and the counts are exact
            for i in range(0, len(out), 40):
                for d in out[i : i + 40]:
                    raw.sendto(d, dest)
                n = base + min(i + 40, len(out))
                client.wait(lambda c, n=n: st()["vehicles"][0]["link"]["datagrams_in"] >= n, 5.0, "delivery")

            def settled():
                s = st()
                v = s["vehicles"][0] if s else None
                return (
                    v
                    if v and v["counters"]["nan_setpoints"] >= 50 and v["link"]["unknown_messages"] >= 50
                    else None
                )

            v = client.wait(lambda c: settled(), 10.0, "the counters in the status key")
            assert v["counters"]["nan_setpoints"] == 50
            assert v["counters"]["invalid_setpoints"] == 3
            assert v["counters"]["vision_rejected"] == 1
            assert v["counters"]["setpoints"] == 0
            assert v["link"]["bad_frames"] >= 100
            assert v["link"]["handler_errors"] == 0
            assert not v["armed"], "a corrupted arm command was obeyed"
            assert v["mode"] == "HOLD"
            nan_texts = client.text_with("non-finite")
            assert len(nan_texts) == 1, client.texts

            # the vehicle still works: heartbeats keep coming, it arms, telemetry flows
            n_hb = client.counts["HEARTBEAT"]
            client.pump(2.6)
            assert client.counts["HEARTBEAT"] - n_hb >= 2
            assert client.rate_hz("LOCAL_POSITION_NED", 1.0) == pytest.approx(30.0, rel=0.25)
            assert client.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
            assert client.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
            assert sim.alive()
            # a flood does not spiral: the loop skips ahead if it must and keeps running
            for _ in range(3000):
                raw.sendto(rng.randbytes(200), dest)
            client.wait_msg("HEARTBEAT", 3.0)
            loop = client.wait(lambda c: (st() or {}).get("loop"), 3.0, "loop stats")
            assert abs(loop["drift_ms"]) < 50.0
    finally:
        raw.close()
        client.close()


@pytest.mark.parametrize("steps_per_wake", [1, 2])
def test_realtime_loop_keeps_wall_time(steps_per_wake):
    cfg = parse_config({"zenoh": {"enabled": False}, "physics_hz": 500})
    world = World(cfg, network=False)
    loop = RealtimeLoop(world.step, world.dt_s, max_lag_s=0.25, steps_per_wake=steps_per_wake)
    stop = threading.Event()
    t = threading.Thread(target=loop.run, args=(stop,), daemon=True)
    t.start()
    time.sleep(6.0)
    s = loop.stats()
    stop.set()
    t.join(2.0)
    assert not t.is_alive()
    # the loop's own accounting: wall time elapsed vs the ticks it ran (or deliberately skipped)
    assert abs(s["drift_ms"]) < 5.0 + steps_per_wake * 2.0, s
    assert s["wall_elapsed_s"] > 5.9
    behind_s = s["wall_elapsed_s"] - s["sim_time_s"]
    assert behind_s == pytest.approx(s["skipped_steps"] * world.dt_s, abs=0.005), s
    assert world.steps == loop.steps and world.t_s == pytest.approx(loop.steps * world.dt_s)


def test_realtime_loop_skips_ahead_instead_of_spiralling():
    clock = [0.0]
    calls = []

    def slow_step():
        calls.append(clock[0])
        clock[0] += 0.0005
        if len(calls) == 100:
            clock[0] += 1.0  # a one-second stall (e.g. the machine was suspended)

    loop = RealtimeLoop(slow_step, 0.002, max_lag_s=0.1, clock=lambda: clock[0])
    loop._wait = lambda timeout_s: clock.__setitem__(0, clock[0] + timeout_s)
    loop.run(threading.Event(), max_steps=400)
    s = loop.stats()
    assert s["lag_events"] == 1
    assert s["skipped_steps"] == pytest.approx(1.0 / 0.002, abs=2)
    assert abs(s["drift_ms"]) < 2.0


def _frame_tick_lags(use_on_time: bool) -> tuple[list[float], RealtimeLoop]:
    """400 ticks of 2 ms in groups of 2 on a fake clock, each costing 0.4 ms, a mocap frame on
    every 5th tick (100 Hz at 500 Hz physics); returns how late each frame tick ran after its
    deadline (s)."""
    dt = 0.002
    clock = [0.0]
    late = {}
    run = [0]

    def step():
        late[run[0]] = clock[0] - run[0] * dt
        clock[0] += 0.0004
        run[0] += 1

    def frame_ahead(i):
        # tick k ends at sim time (k + 1) * dt, where a frame is due when k % 5 == 4
        return (run[0] + i) % 5 == 4

    loop = RealtimeLoop(
        step, dt, steps_per_wake=2, clock=lambda: clock[0], on_time=frame_ahead if use_on_time else None
    )
    loop._wait = lambda timeout_s: clock.__setitem__(0, clock[0] + timeout_s)
    loop.run(threading.Event(), max_steps=400)
    return [late[k] for k in range(4, 400, 5)], loop


def test_realtime_loop_runs_on_time_ticks_at_their_own_deadline():
    lags, loop = _frame_tick_lags(True)
    # alone at its deadline: not even behind a group partner's 0.4 ms of compute
    assert max(lags) < 1e-9, max(lags)
    assert loop.steps == 400 and abs(loop.stats()["drift_ms"]) < 4.0
    # without on_time every other frame waits for its group partner: one period late
    lags_grouped, _ = _frame_tick_lags(False)
    assert max(lags_grouped) > 0.0015


def test_mocap_frame_leaves_before_its_ticks_telemetry():
    """Four vehicles, 1 s of sim time: in a tick that publishes a mocap frame, the frame goes
    out before any MAVLink telemetry (every stream falls due in the frame's tick at multiples of
    0.1 s)."""
    from sim.mocap import MocapSystem

    cfg = parse_config(
        {
            "vehicles": [{"start_enu_m": [float(i), 0.0, 0.0]} for i in range(4)],
            "zenoh": {"enabled": False},
            "physics_hz": 500,
            "mocap": {"rate_hz": 100.0},
        }
    )
    world = World(cfg, network=False)
    events: list[tuple[int, str]] = []
    world.mocap = MocapSystem(
        cfg.mocap, lambda key, payload: events.append((world.steps, "mocap")) or True, seed=1, epoch_s=0.0
    )
    for wv in world.vehicles:
        wv.autopilot._send = lambda msg: events.append((world.steps, "mav"))
    world.open()
    while world.t_s < 1.0 - 1e-9:
        world.step()
    world.close()
    by_tick: dict[int, list[str]] = {}
    for tick, kind in events:
        by_tick.setdefault(tick, []).append(kind)
    frame_ticks = [k for k, v in by_tick.items() if "mocap" in v]
    assert len(frame_ticks) == pytest.approx(100, abs=1)
    shared = [v for k, v in by_tick.items() if "mocap" in v and "mav" in v]
    assert shared, "no tick carried both: the ordering was not exercised"
    for kinds in shared:
        assert kinds.index("mav") > max(i for i, k in enumerate(kinds) if k == "mocap"), kinds
