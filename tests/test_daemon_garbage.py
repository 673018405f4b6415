"""Garbage on every key the daemon subscribes to: it keeps flying and counts the drops.

One simulator and one daemon (with a configured peer 2 that does not exist, so the daemon
subscribes to ``flightd/2/state``). While the vehicle tracks, a publisher thread sends a
rotating set of bad payloads at ~40 Hz per key on: own mocap, target mocap, the peer's state,
the vehicle's and the fleet's command keys and the debug key; plus a liveliness token whose
key names no vehicle. The daemon must stay in ``track`` in OFFBOARD at z_d, and its published
``drops`` must count bad payloads for each of those keys.
"""

from __future__ import annotations

import glob
import json
import math
import os
import threading
import time

import numpy as np
import pytest

from flightd.io import wire
from flightd.io.cdr import encode_raw
from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

Z_D = 1.5


def _garbage_common() -> list[bytes]:
    rnd = np.random.default_rng(7)
    return [
        b"",
        b"\x00",
        bytes(rnd.integers(0, 256, 120, dtype=np.uint8)),
        b"{not json",
        b"\xff\xfe\xfd" * 10,
        json.dumps({"v": 1, "hello": "world"}).encode(),
        b"[" * 5000,
        b"x" * (70 * 1024),
    ]


def _garbage_pose(now_s: float) -> list[bytes]:
    sec, ns = int(now_s), int((now_s % 1) * 1e9)
    return [
        encode_raw(sec, ns, "world", (math.nan, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)),
        encode_raw(sec, ns, "world", (0.0, 0.0, math.inf), (0.0, 0.0, 0.0, 1.0)),
        encode_raw(sec, ns, "world", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 5.0)),  # not a unit quaternion
        encode_raw(sec + 10_000, ns, "world", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)),  # far future
        encode_raw(sec, ns, "world", (1000.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)),  # a 1 km jump
        encode_raw(sec, ns, "world", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))[:30],  # truncated
    ]


def _garbage_state() -> list[bytes]:
    st = wire.VehicleState(
        vehicle_id=3,
        stamp_s=time.time(),
        mission_state="track",
        position_m=[0, 0, 1.5],
        velocity_m_s=[0, 0, 0],
        q=[1, 0, 0, 0],
    )
    good = json.loads(wire.encode_state(st))
    bad_q = dict(good, vehicle_id=2, q=[2.0, 0, 0, 0])
    nan_pos = json.dumps(dict(good, vehicle_id=2)).replace("1.5", "NaN")
    return [
        wire.encode_state(st),
        json.dumps(bad_q).encode(),
        nan_pos.encode(),
        json.dumps(dict(good, vehicle_id=2, armed=1)).encode(),
    ]


def _garbage_cmd() -> list[bytes]:
    good = {"v": 1, "command": "land", "seq": 1, "stamp_s": time.time(), "sender": "x"}
    return [
        json.dumps(dict(good, command="selfdestruct")).encode(),
        json.dumps(dict(good, seq=-1)).encode(),
        json.dumps(dict(good, extra=1)).encode(),
        json.dumps({k: v for k, v in good.items() if k != "seq"}).encode(),
        b'{"v":1,"command":"land","seq":1,"stamp_s":NaN,"sender":"x"}',
        b'{"v":1,"command":"land","command":"land","seq":1,"stamp_s":1,"sender":"x"}',
    ]


@pytest.fixture(scope="module")
def gstack(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("garbage"))
    s = Stack(
        out,
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        vehicle_cfg={"peers": [2], "formation": {"slots": 2, "altitude_m": Z_D}},
    )
    try:
        s.start()
        yield s
    finally:
        s.close()


def test_garbage_everywhere_keeps_flying_and_counts_drops(gstack):
    s = gstack
    s.wait_mission(1, "ready", 90)
    s.command("start", 1)
    s.wait_mission(1, "track", 90)
    # the take-off transient is over before the garbage starts
    s.wait(
        lambda: abs((v := s.state(1)).position_m[2] - Z_D) <= 0.05 and abs(v.velocity_m_s[2]) < 0.05,
        30,
        "settled at z_d",
    )
    keys = {
        "mocap/uav1/pose": "pose",
        "mocap/target/pose": "pose",
        "flightd/2/state": "state",
        "flightd/1/cmd": "cmd",
        "flightd/all/cmd": "cmd",
        "flightd/1/debug": "debug",
    }
    pubs = {k: s.bus.publisher(k, realtime=True) for k in keys}
    token = s.bus.declare_liveliness("flightd/x/alive")
    stop = threading.Event()
    sent = dict.fromkeys(keys, 0)

    def spam():
        i = 0
        while not stop.is_set():
            for k, kind in keys.items():
                choices = _garbage_common()
                if kind == "pose":
                    choices += _garbage_pose(time.time())
                elif kind == "state":
                    choices += _garbage_state()
                elif kind in ("cmd", "debug"):
                    choices += _garbage_cmd()
                    if kind == "debug":
                        choices.append(json.dumps({"command": "debug_stall", "seconds": 1}).encode())
                pubs[k].put(choices[i % len(choices)])
                sent[k] += 1
            i += 1
            time.sleep(0.025)

    th = threading.Thread(target=spam, daemon=True)
    t_spam_ns = time.time_ns()
    th.start()
    zs = []
    try:
        t_end = time.monotonic() + 8.0
        while time.monotonic() < t_end:
            st = s.state(1)
            assert st.mission_state == "track", (st.mission_state, st.last_error)
            assert s.sim_vehicle(1)["mode"] == "OFFBOARD"
            zs.append(st.position_m[2])
            time.sleep(0.1)
    finally:
        stop.set()
        th.join(5)
        t_spam_end_ns = time.time_ns()
    token.undeclare()
    zs = np.array(zs)
    assert np.all(np.abs(zs - Z_D) < 0.15), (zs.min(), zs.max())
    assert s.daemons[1].alive()
    drops = s.state(1).drops
    for k in keys:
        assert drops.get(k, 0) > 0, (k, drops)
    assert drops.get("flightd/x/alive", 0) >= 1, drops
    # every payload on these keys is bad; a few may be overwritten by the next before the loop
    # takes them (latest-value delivery), none is counted twice
    for k in ("flightd/2/state", "flightd/1/cmd", "flightd/all/cmd", "flightd/1/debug"):
        assert 0.5 * sent[k] <= drops[k] <= sent[k], (k, drops[k], sent[k])
    print("sent", sent, "drops", drops)
    assert s.sim_vehicle(1)["counters"]["nan_setpoints"] == 0
    log_text = s.daemons[1].text()
    assert "Traceback" not in log_text, log_text[-3000:]
    # the vehicle still obeys real commands afterwards
    s.command("land", 1)
    s.wait_mission(1, ("landed", "preflight", "ready"), 60)
    assert s.stop_daemon(1, timeout_s=20) == 0
    # the flight log shows the control loop kept its rate under the garbage, every setpoint finite
    from flightd.config import load_vehicle_config
    from flightd.io.flightlog import read_messages

    rate_hz = load_vehicle_config(s.vehicle_yamls[0]).control.rate_hz
    logs = sorted(glob.glob(os.path.join(s.out_dir, "uav1", "flight-uav1-*.mcap")))
    assert logs, os.listdir(os.path.join(s.out_dir, "uav1"))
    sps = [
        m
        for p in logs
        for topic, t_ns, m in read_messages(p)
        if topic == "/setpoint" and t_spam_ns <= t_ns <= t_spam_end_ns
    ]
    window_s = (t_spam_end_ns - t_spam_ns) / 1e9
    assert len(sps) >= 0.5 * rate_hz * window_s, (len(sps), rate_hz, window_s)
    assert all(math.isfinite(m[k]) for m in sps for k in ("roll_deg", "pitch_deg", "yaw_deg", "thrust_norm"))
    assert all(0.0 <= m["thrust_norm"] <= 1.0 for m in sps)
