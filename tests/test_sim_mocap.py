"""The world around the vehicles: simulated motion capture on real Zenoh (rate, content, wire
format), its noise / dropout / freeze / latency model, ground-truth recording and scripted
disturbances."""

from __future__ import annotations

import csv
import json
import math
import threading
import time

import numpy as np
import pytest

from flightd.errors import DecodeError
from flightd.geometry import quaternion as quat
from flightd.io.cdr import Pose, decode_pose_stamped, encode_pose_stamped
from sim.cli import SimProcess
from sim.config import FreezeWindow, MocapConfig, parse_config
from sim.mocap import MocapSystem
from sim.world import World
from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config

RATE_HZ = 100.0
STARTS = [([1.0, 2.0, 0.0], 90.0), ([-1.0, 0.5, 0.0], 0.0)]
TARGET = {"kind": "static", "position_m": [0.5, -0.5, 0.0], "yaw_rad": 0.3}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    zport = free_tcp_port()
    vehicles = [
        {
            "start_enu_m": p,
            "yaw_enu_deg": y,
            "mavlink_port": free_udp_port(),
            "mavlink_local_port": free_udp_port(),
        }
        for p, y in STARTS
    ]
    cfg = {
        "vehicles": vehicles,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
        "mocap": {"rate_hz": RATE_HZ},
        "target": TARGET,
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_mocap")).start()
    p.zenoh_port = zport
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


@pytest.mark.fullstack
def test_mocap_poses_on_zenoh_at_the_configured_rate(sim):
    from flightd.io.bus import Bus

    lock = threading.Lock()
    samples: dict[str, list[tuple[float, bytes]]] = {}

    def on_sample(s):
        with lock:
            samples.setdefault(str(s.key_expr), []).append(
                (time.monotonic(), bytes(s.payload.to_bytes()), time.time())
            )

    keys = ["mocap/uav1/pose", "mocap/uav2/pose", "mocap/target/pose"]
    with Bus.open(zenoh_peer_config(free_tcp_port(), [sim.zenoh_port])) as bus:
        sub = bus.session.declare_subscriber("mocap/**", on_sample)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            with lock:
                if all(len(samples.get(k, ())) > 10 for k in keys):
                    break
            time.sleep(0.05)
        with lock:
            n0 = {k: len(samples.get(k, ())) for k in keys}
        t0 = time.monotonic()
        time.sleep(3.0)
        with lock:
            t1 = time.monotonic()
            counts = {k: len(samples[k]) - n0[k] for k in keys}
            last = {k: samples[k][-1][1] for k in keys}
            recent = samples["mocap/uav1/pose"][-200:]
            delays = [t_wall - decode_pose_stamped(b).stamp_s for _, b, t_wall in recent]
        sub.undeclare()
    for k in keys:
        rate = counts[k] / (t1 - t0)
        assert rate == pytest.approx(RATE_HZ, rel=0.05), f"{k}: {rate:.1f} Hz"
    now = time.time()
    for i, (p, yaw_deg) in enumerate(STARTS):
        pose = decode_pose_stamped(last[f"mocap/uav{i + 1}/pose"])
        assert pose.frame_id == "world"
        assert pose.position_m == pytest.approx(p, abs=1e-9)
        assert quat.angle_between(pose.q, quat.from_yaw(math.radians(yaw_deg))) < 1e-6
        assert abs(pose.stamp_s - now) < 0.5  # stamped with the wall clock, like a ROS driver
    # stamped with the capture time: the epoch is taken when the real-time loop starts, not ~0.1 s
    # earlier when the simulator began opening its sockets. Scheduling on a loaded machine only
    # ever adds delay, so the least-delayed tenth of the samples shows the stamp's own offset.
    quick = float(np.percentile(delays, 10))
    assert -0.002 < min(delays) and quick < 0.03, (min(delays), quick, float(np.median(delays)))
    target = decode_pose_stamped(last["mocap/target/pose"])
    assert target.position_m == pytest.approx(TARGET["position_m"])
    assert quat.angle_between(target.q, quat.from_yaw(0.3)) < 1e-6


def test_decoder_rejects_malformed_payloads():
    good = encode_pose_stamped(Pose(1.5, "world", [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]))
    assert decode_pose_stamped(good).position_m == pytest.approx([1.0, 2.0, 3.0])
    for bad in (b"", good[:10], good[:-8], b"\xff" * len(good), b"\x00\x07\x00\x00" + good[4:]):
        with pytest.raises(DecodeError) as e:
            decode_pose_stamped(bad)
        assert str(e.value)  # says what is wrong


class _Collect:
    def __init__(self):
        self.out: list[tuple[float, str, Pose]] = []
        self.t_s = 0.0

    def __call__(self, key: str, payload: bytes) -> bool:
        self.out.append((self.t_s, key, decode_pose_stamped(payload)))
        return True


def _run(cfg: MocapConfig, duration_s: float, dt_s: float = 0.002, seed: int = 3):
    sink = _Collect()
    m = MocapSystem(cfg, sink, seed=seed, epoch_s=0.0)
    p = np.array([1.0, -2.0, 0.5])
    q = quat.from_yaw(0.4)
    for k in range(1, round(duration_s / dt_s) + 1):
        sink.t_s = k * dt_s
        m.tick(sink.t_s, lambda: {"a": (p.copy(), q.copy()), "b": (p.copy(), q.copy())})
    return m, sink, p, q


def test_mocap_model_noise_dropouts_freeze_and_latency():
    m, sink, p, q = _run(MocapConfig(rate_hz=120.0), 2.0)
    assert len([s for s in sink.out if s[1] == "mocap/a/pose"]) == pytest.approx(240, abs=1)
    assert all(np.array_equal(s[2].position_m, p) for s in sink.out)

    cfg = MocapConfig(rate_hz=100.0, position_noise_std_m=0.01, attitude_noise_std_rad=0.02)
    _, sink, p, q = _run(cfg, 5.0)
    pos = np.array([s[2].position_m for s in sink.out])
    assert pos.std(axis=0) == pytest.approx([0.01] * 3, rel=0.15)
    assert pos.mean(axis=0) == pytest.approx(p, abs=0.003)
    ang = np.array([quat.angle_between(s[2].q, q) for s in sink.out])
    # the angle of a 3-D Gaussian rotation vector (std 0.02 per axis): mean 0.02 * sqrt(8/pi)
    assert ang.mean() == pytest.approx(0.02 * math.sqrt(8 / math.pi), rel=0.1)

    m, sink, _, _ = _run(MocapConfig(rate_hz=100.0, drop_fraction=0.25), 5.0)
    assert m.counters["dropped"] / (2 * m.counters["frames"]) == pytest.approx(0.25, abs=0.04)
    assert len(sink.out) == m.counters["published"]

    freeze = FreezeWindow(t_s=1.0, duration_s=0.5, body="a")
    _, sink, _, _ = _run(MocapConfig(rate_hz=100.0, freezes=[freeze]), 2.0)
    a_times = [s[2].stamp_s for s in sink.out if s[1] == "mocap/a/pose"]
    b_times = [s[2].stamp_s for s in sink.out if s[1] == "mocap/b/pose"]
    assert not [t for t in a_times if 1.0 <= t < 1.5]
    assert [t for t in a_times if t >= 1.5] and len([t for t in b_times if 1.0 <= t < 1.5]) == 50

    _, sink, _, _ = _run(MocapConfig(rate_hz=100.0, latency_s=0.05), 1.0)
    delays = np.array([t_pub - s.stamp_s for t_pub, _, s in sink.out])
    assert delays.min() >= 0.05 - 1e-9 and delays.max() < 0.05 + 0.0021


def test_truth_csv_and_disturbances(tmp_path):
    path = tmp_path / "truth.csv"
    cfg = parse_config(
        {
            "vehicles": [{"start_enu_m": [0.0, 0.0, 0.0]}, {"start_enu_m": [3.0, 0.0, 5.0]}],
            "zenoh": {"enabled": False},
            "truth_csv": {"path": str(path), "rate_hz": 50.0},
            "target": {"kind": "waypoints", "waypoints_m": [[0, 0, 0], [10, 0, 0]], "speed_m_s": 1.0},
            "disturbances": [
                {"kind": "push", "t_s": 0.2, "vehicle_id": 1, "displacement_m": [0.5, 0.0, 0.0]},
                {
                    "kind": "gust",
                    "t_start_s": 0.1,
                    "duration_s": 0.5,
                    "force_n": [2.0, 0.0, 0.0],
                    "vehicle_id": 2,
                },
            ],
        }
    )
    w = World(cfg, network=False)
    w.open()
    while w.t_s < 0.19:
        w.step()
    assert w.vehicles[0].vehicle.state.p_m[0] == 0.0
    while w.t_s < 0.61:
        w.step()
    # the push moved vehicle 1 by 0.5 m east; the gust gave falling vehicle 2 2 N * 0.5 s / 1 kg
    assert w.vehicles[0].vehicle.state.p_m[0] == pytest.approx(0.5)
    assert w.vehicles[1].vehicle.state.v_m_s[0] == pytest.approx(1.0, abs=0.01)
    while w.t_s < 1.0 - 1e-9:
        w.step()
    w.close()
    lines = path.read_text().splitlines()
    rows = list(csv.DictReader(lines))  # a plain CSV: the epoch is in the sidecar
    meta = json.loads((tmp_path / "truth.json").read_text())
    assert meta["wall_epoch_s"] == pytest.approx(w.epoch_s, abs=1e-6)
    assert meta["columns"] == list(rows[0])
    assert list(rows[0]) == ["t_s", "body", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"]
    by_body: dict[str, list[dict]] = {}
    for r in rows:
        by_body.setdefault(r["body"], []).append(r)
    assert set(by_body) == {"uav1", "uav2", "target"}
    assert len(by_body["target"]) == pytest.approx(50, abs=1)
    last_target = by_body["target"][-1]
    assert float(last_target["x_m"]) == pytest.approx(float(last_target["t_s"]) * 1.0, abs=1e-3)
    t = np.array([float(r["t_s"]) for r in by_body["uav2"]])
    assert np.diff(t) == pytest.approx(np.full(len(t) - 1, 0.02), abs=1e-6)


def test_batched_and_scalar_physics_fly_the_same():
    def world(batch: bool) -> World:
        cfg = parse_config(
            {
                "vehicles": [{"start_enu_m": [2.0 * i, 0.0, 0.0]} for i in range(3)]
                + [{"flavour": "ardupilot", "airframe": {"mass_kg": 1.2}}],
                # eq. 16 batches through sim.batch (the own loops: tests/test_batch_plant.py)
                "vehicle_defaults": {"inner_loop": "paper"},
                "zenoh": {"enabled": False},
                "disturbances": [
                    {"kind": "gust", "t_start_s": 2.0, "duration_s": 1.0, "force_n": [0.5, 0, 0]}
                ],
            }
        )
        w = World(cfg, network=False, batch=batch)
        w.step()
        for wv in w.vehicles[:3]:
            assert wv.autopilot.arm()[0]
            wv.autopilot.on_takeoff_command(math.nan)
        return w

    a, b = world(True), world(False)
    assert [len(m) for m, _ in a.groups] == [3] and len(a._singles) == 1  # the heavier one alone

    def compare(tol_m: float) -> None:
        for va, vb in zip(a.vehicles, b.vehicles, strict=True):
            sa, sb = va.vehicle.state, vb.vehicle.state
            assert sa.p_m == pytest.approx(sb.p_m, abs=tol_m)
            assert sa.q == pytest.approx(sb.q, abs=tol_m)

    for _ in range(990):  # to t = 1.98 s, before the gust
        a.step()
        b.step()
    compare(1e-9)
    for _ in range(1010):
        a.step()
        b.step()
    # the batch integrates the gust inside RK4, the scalar path adds F/m dt after each step
    compare(1e-3)
    assert a.vehicles[0].vehicle.state.p_m[2] > 2.0 and a.vehicles[0].autopilot.mode == "HOLD"


@pytest.mark.parametrize("latency_s, jitter_s", [(0.0, 0.0), (0.013, 0.0), (0.010, 0.002), (0.004, 0.005)])
def test_output_due_predicts_exactly_the_ticks_that_publish(latency_s, jitter_s):
    """The real-time loop schedules on ``output_due``: it must be true at the ticks that publish
    and (apart from ticks where a late frame is also taken) nowhere else."""
    sink = _Collect()
    cfg = MocapConfig(rate_hz=120.0, latency_s=latency_s, latency_jitter_s=jitter_s)
    m = MocapSystem(cfg, sink, seed=1, epoch_s=0.0)
    p, q = np.zeros(3), quat.from_yaw(0.0)
    predicted, published = [], []
    for k in range(1, 1001):
        t = k * 0.002
        predicted.append(m.output_due(t))
        n0 = len(sink.out)
        sink.t_s = t
        m.tick(t, lambda: {"a": (p.copy(), q.copy())})
        published.append(len(sink.out) > n0)
    assert sum(published) > 200
    assert [k for k, (a, b) in enumerate(zip(predicted, published, strict=True)) if a != b] == []


def test_latency_jitter_per_frame():
    cfg = MocapConfig(rate_hz=100.0, latency_s=0.01, latency_jitter_s=0.004)
    _, sink, _, _ = _run(cfg, 4.0)
    delays = np.array([t_pub - s.stamp_s for t_pub, _, s in sink.out])
    assert delays.min() >= 0.01 - 1e-9 and delays.max() < 0.014 + 0.0021
    # on the 2 ms tick grid, 10 ms + U(0, 4 ms) is released after 12 or 14 ms, about half each
    assert set(np.round(delays, 4)) == {0.012, 0.014}
    assert np.mean(np.round(delays, 4) == 0.014) == pytest.approx(0.5, abs=0.15)
    # one delay per frame for all bodies
    by_stamp: dict[float, set] = {}
    for t_pub, _, s in sink.out:
        by_stamp.setdefault(round(s.stamp_s, 6), set()).add(round(t_pub, 6))
    assert all(len(v) == 1 for v in by_stamp.values())
    # jitter draws do not disturb the noise stream
    a = _run(MocapConfig(rate_hz=100.0, position_noise_std_m=0.01), 1.0)[1]
    b = _run(MocapConfig(rate_hz=100.0, position_noise_std_m=0.01, latency_jitter_s=0.004), 1.0)[1]
    assert [s[2].position_m.tolist() for s in a.out][:50] == [s[2].position_m.tolist() for s in b.out][:50]


def test_mocap_presets():
    from flightd.errors import ConfigError
    from sim.config import parse_config

    ideal = parse_config({}).mocap
    assert (ideal.latency_s, ideal.latency_jitter_s, ideal.position_noise_std_m, ideal.drop_fraction) == (
        0,
        0,
        0,
        0,
    )
    real = parse_config({"mocap": {"preset": "realistic"}}).mocap
    assert real.latency_s == 0.010 and real.latency_jitter_s == 0.002 and real.drop_fraction == 0.01
    assert real.position_noise_std_m == 0.0005 and real.attitude_noise_std_rad == pytest.approx(
        math.radians(0.1)
    )
    mixed = parse_config({"mocap": {"preset": "realistic", "latency_s": 0.03}}).mocap
    assert mixed.latency_s == 0.03 and mixed.drop_fraction == 0.01
    with pytest.raises(ConfigError) as e:
        parse_config({"mocap": {"preset": "vicon"}})
    assert "mocap.preset" in str(e.value) and "realistic" in str(e.value)
