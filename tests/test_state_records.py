"""The state publisher's flight-log records, encoded on the flight log's writer thread: the
direct pose encoders give the very bytes the generic JSON path gives, and the records a
publisher writes are those it wrote when it encoded them itself."""

from __future__ import annotations

import json
import math
import random
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from flightd.io import foxglove_schemas as fx
from flightd.io.flightlog import encode_json
from flightd.vehicle.outputs import FlightRecorder, encode_frame_transform, encode_pose_in_frame
from tests.helpers import offline_vehicle_config


def _generic(build, values):
    """``encode_json(build(*values))``, or the exception type it raises."""
    try:
        return encode_json(build(*values))
    except (TypeError, ValueError, OverflowError, IndexError) as e:
        return type(e)


def _direct(encode, values):
    try:
        return encode(values)
    except (TypeError, ValueError, OverflowError, IndexError) as e:
        return type(e)


def _pose(rng):
    p = tuple(rng.uniform(-1e3, 1e3) * 10 ** rng.randint(-8, 2) for _ in range(3))
    q = tuple(rng.uniform(-1.0, 1.0) for _ in range(4))
    return p, q


def test_same_bytes_as_the_generic_path_for_usual_poses():
    rng = random.Random(11)
    for _ in range(2000):
        p, q = _pose(rng)
        t_ns = rng.randint(0, 2**63)
        tf = (t_ns, "world", f"uav{rng.randint(1, 255)}", p, q)
        assert encode_frame_transform(tf) == encode_json(fx.frame_transform(*tf))
        ref = (t_ns, "world", p, fx.yaw_quat(rng.uniform(-7.0, 7.0)))
        assert encode_pose_in_frame(ref) == encode_json(fx.pose_in_frame(*ref))


@pytest.mark.parametrize(
    "bad", [math.nan, math.inf, -math.inf, 1e308, np.float64(0.25), np.float32(0.5), 3, True, -0.0]
)
def test_same_bytes_or_the_same_error_for_unusual_values(bad):
    p0, q0 = (0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0)
    cases = []
    for i in range(3):
        p = list(p0)
        p[i] = bad
        cases.append((1_797_000_000_123_456_789, tuple(p), q0))
    for i in range(4):
        q = list(q0)
        q[i] = bad
        cases.append((5, p0, tuple(q)))
    cases.append((0, (1e308, 1e308, 1e308), q0))  # finite values whose sum overflows
    cases.append((bad, p0, q0))  # the time itself
    cases.append((np.int64(7), p0, q0))
    cases.append((-1, p0, q0))
    for t_ns, p, q in cases:
        for frame in ("world", 'quo"te ü ☃'):
            tf = (t_ns, frame, "uav1", p, q)
            assert _direct(encode_frame_transform, tf) == _generic(fx.frame_transform, tf)
            ref = (t_ns, frame, p, q)
            assert _direct(encode_pose_in_frame, ref) == _generic(fx.pose_in_frame, ref)
    # other shapes and kinds: the generic path decides
    for tf in (
        (1, "world", 7, p0, q0),
        (1, "world", "uav1", np.array(p0), q0),
        (1, "w", "c", (1.0, 2.0), q0),
    ):
        assert _direct(encode_frame_transform, tf) == _generic(fx.frame_transform, tf)


def _tracking_daemon(tmp_path):
    """A daemon offline, flight log on, in the state a tracking daemon is in (own and target
    mocap fed, commanding a setpoint)."""
    from flightd.vehicle import control_step as cs
    from flightd.vehicle.daemon import Daemon

    cfg = offline_vehicle_config(
        tmp_path / "v.yaml",
        {"log": {"flight_log": True, "dir": str(tmp_path / "logs")}},
    )
    d = Daemon(cfg)
    d.recorder.open()
    now = time.monotonic()
    cl = d.control_loop
    for k in range(5):
        t = now - 0.05 + 0.01 * k
        cl.self_track.update(t, (0.1 * k, 0.2, 1.5), (0.99, 0.01, 0.02, 0.1), t)
        cl.target_track.update(t, (1.0, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0), t)
    cl.last_setpoint = cs.Setpoint(
        1.25, -0.75, 87.5, 0.51, (0.12, 0.34, 1.5), (0.01, -0.02, 0.0), 0.3, (0.1, 0.2, 9.8), "", 0.49, 0.12
    )
    d.gate.start()
    return d


def test_publisher_records_are_what_it_encoded_itself(tmp_path):
    """``/tf``, ``/reference``, ``/scene``, ``/state`` and ``/timing`` queued for the writer come
    out byte for byte as the dicts the publisher built, encoded by ``encode_json``, at the log
    time that is the records' own time stamp."""
    d = _tracking_daemon(tmp_path)
    pub = d.publisher
    try:
        msg = pub.state_values(time.monotonic())
        assert msg.reference_m is not None  # commanding: a /reference too
        pub.record_pose(msg)
        pub.record_scene(time.monotonic(), 1.25)
        pub.record_state(msg, time.monotonic())
        timing = {"loop_dt_s": {"p50": 10.0, "p99": math.nan}, "n": np.int64(3)}
        d.recorder.log_record("/timing", timing)
        fl = d.recorder._log
        assert fl.written + len(fl._queue) >= 5
    finally:
        d.recorder.close({"final": True})
    (path,) = (tmp_path / "logs").glob("*.mcap")
    with open(path, "rb") as f:
        got = {ch.topic: (m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages()}
    t_tf, tf = got["/tf"]
    assert tf == encode_json(fx.frame_transform(t_tf, fx.WORLD_FRAME, "uav1", msg.position_m, msg.q))
    t_ref, ref = got["/reference"]
    q = fx.yaw_quat(msg.yaw_ref_rad)
    assert ref == encode_json(fx.pose_in_frame(t_ref, fx.WORLD_FRAME, msg.reference_m, q))
    assert t_ref == t_tf
    scene = json.loads(got["/scene"][1])
    assert next(e["id"] for e in scene["entities"]) == "target"
    assert all(e["timestamp"] == fx.stamp(got["/scene"][0]) for e in scene["entities"])
    state = json.loads(got["/state"][1])
    assert state["position_m"] == list(msg.position_m) and state["mission_state"] == msg.mission_state
    assert got["/timing"][1] == encode_json({"final": True})  # the last /timing: close()'s
    with open(path, "rb") as f:
        timings = [m.data for _, ch, m in make_reader(f).iter_messages(topics=["/timing"])]
    assert timings[0] == encode_json(timing) == b'{"loop_dt_s":{"p50":10.0,"p99":null},"n":3}'


class _OldKindOfWriter:
    """A flight log without ``log_values`` (the recorder's factory may make any writer)."""

    def __init__(self, path):
        self.records = []

    def log(self, topic, t_ns, msg):
        self.records.append((topic, t_ns, msg))
        return True

    def close(self):
        pass


def test_a_writer_without_log_values_gets_the_dicts(tmp_path):
    cfg = offline_vehicle_config(tmp_path / "v.yaml", {"log": {"dir": str(tmp_path / "logs")}})
    rec = FlightRecorder(cfg, factory=_OldKindOfWriter)
    rec.open()
    rec.log_record("/state", {"a": 1}, 42)
    tf = (42, "world", "uav1", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))
    rec.log_values("/tf", encode_frame_transform, tf, lambda v: fx.frame_transform(*v), 42)
    assert rec._log.records == [("/state", 42, {"a": 1}), ("/tf", 42, fx.frame_transform(*tf))]


class _CountingWriter(_OldKindOfWriter):
    """A writer of another kind that counts its drops only in ``counters()``."""

    def counters(self):
        return {"written": 0, "dropped": 4, "encode_errors": 0}


def test_drops_agree_with_the_counters(tmp_path):
    from flightd.io.flightlog import FlightLog
    from tests.helpers import wait_until

    cfg = offline_vehicle_config(tmp_path / "v.yaml", {"log": {"dir": str(tmp_path / "logs")}})

    def full_disk(path):
        return FlightLog(path, opener=lambda _p: open("/dev/full", "wb"), flush_period_s=0.05)

    rec = FlightRecorder(cfg, factory=full_disk)
    rec.open()
    assert rec.drops() == {}
    wait_until(lambda: rec._log.write_error is not None, 10.0, 0.01, "the writer sees the full disk")
    for i in range(7):
        rec.log_record("/state", {"i": i})
    assert rec.drops() == {"flight_log": 7} == {"flight_log": rec.counters()["flight_log_dropped"]}
    rec.close({})
    other = FlightRecorder(cfg, factory=_CountingWriter)
    other.open()
    assert other.drops() == {"flight_log": 4} == {"flight_log": other.counters()["flight_log_dropped"]}
