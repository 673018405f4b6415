"""The simulator's live view (``flightd-sim --live`` and ``flightd sim --live``, :mod:`sim.live`)
seen by a real WebSocket client: channels advertised with their schemas, FrameTransforms and
SceneUpdate decoded with the schemas the server advertises, vehicle poses equal to the
simulator's truth while one vehicle takes off under MAVSDK, a daemon's reference drawn where its
state message puts it; and a whole ``flightd sim --live`` mission watched as it flies, its
decoded poses against the run's truth.csv."""

from __future__ import annotations

import asyncio
import base64
import bisect
import datetime as dt
import json
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from flightd.io import wire
from flightd.io.cdr import decode_pose_stamped
from sim import live
from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port, wait_until, zenoh_peer_config

pytest.importorskip("foxglove")
pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")

from sim.live_client import SUBPROTOCOLS, LiveClient, entity_positions, translation

STARTS = [[1.0, 0.0, 0.0], [-1.0, 0.5, 0.0]]
TARGET = {
    "kind": "waypoints",
    "waypoints_m": [[0, 0, 0], [2, 0, 0], [2, 1.5, 0]],
    "speed_m_s": 0.3,
    "loop": True,
}
REFERENCE = [0.5, -0.25, 1.25]
STEP = [0.06, 0.08]  # h*: 0.1 m at 53.13 deg from east


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    zport, lport = free_tcp_port(), free_tcp_port()
    vehicles = [
        {"start_enu_m": p, "mavlink_port": free_udp_port(), "mavlink_local_port": free_udp_port()}
        for p in STARTS
    ]
    cfg = {
        "vehicles": vehicles,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
        "mocap": {"rate_hz": 100.0},
        "target": TARGET,
    }
    p = SimProcess(
        cfg, tmp_path_factory.mktemp("sim_live"), extra_args=["--live", "--live-port", str(lport)]
    ).start()
    p.zenoh_port = zport
    p.url = f"ws://127.0.0.1:{lport}"
    p.mavlink_ports = [v["mavlink_port"] for v in vehicles]
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


def test_spacing_and_heading_errors():
    # three vehicles at 0, 90 and 180 degrees: gaps 90, 90, 180 against 120
    err = live.spacing_errors_deg(np.radians([90.0, 0.0, 180.0]))
    assert err == pytest.approx([-30.0, -30.0, 60.0])
    assert live.spacing_errors_deg(np.array([0.3])) == pytest.approx([0.0])
    # facing north (yaw 90 deg), target due west: 90 degrees off; target due north: 0
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    assert live.heading_error_deg(np.zeros(3), q, np.array([-1.0, 0.0, 0.0])) == pytest.approx(90.0)
    assert live.heading_error_deg(np.zeros(3), q, np.array([0.0, 3.0, 0.0])) == pytest.approx(0.0, abs=1e-9)


def test_live_settings_refuse_bad_values():
    for bad in ({"port": 70000}, {"rate_hz": 0.0}, {"rate_hz": 500.0}, {"safety_distance_m": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            live.LiveSettings(**bad)


def check_channels(channels: dict, vehicles: int) -> None:
    """Every topic the view advertises, each with its schema: the well-known ones as protobuf
    with a FileDescriptorSet declaring the message, the scalars as JSON schema."""
    from google.protobuf import descriptor_pb2

    expected = {f"/uav{i}/metrics" for i in range(1, vehicles + 1)} | {
        "/tf",
        "/fleet/metrics",
        "/scene/static",
        "/scene/references",
        "/scene/trails",
    }
    assert set(channels) == expected
    for topic, ch in channels.items():
        if topic == "/tf" or topic.startswith("/scene/"):
            name = "foxglove.FrameTransforms" if topic == "/tf" else "foxglove.SceneUpdate"
            assert (ch.encoding, ch.schema_name, ch.schema_encoding) == ("protobuf", name, "protobuf"), topic
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch.schema))
            declared = {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
            assert name in declared, (topic, declared)
        else:
            assert (ch.encoding, ch.schema_encoding) == ("json", "jsonschema"), topic
            props = json.loads(ch.schema)["properties"]
            want = live.FLEET_METRICS_SCHEMA if topic == "/fleet/metrics" else live.VEHICLE_METRICS_SCHEMA
            assert set(props) == set(want["properties"]), topic


def stamp(d: dict) -> float:
    """Seconds since the epoch of a decoded message's ``timestamp`` (protobuf's JSON form:
    RFC 3339, UTC, fraction present only when not zero)."""
    text = d["timestamp"].rstrip("Z")
    head, _, frac = text.partition(".")
    base = dt.datetime.fromisoformat(head).replace(tzinfo=dt.UTC).timestamp()
    return base + (float("0." + frac) if frac else 0.0)


def transforms(msg: dict) -> list[tuple[str, float, tuple, dict]]:
    """``(child frame, stamp s, translation, rotation)`` of every transform in a decoded
    FrameTransforms message."""
    out = []
    for tf in msg.get("transforms", []):
        out.append((tf["child_frame_id"], stamp(tf), translation(tf), tf.get("rotation", {})))
    return out


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_flightd_sim_live_hands_the_fleet_settings_to_the_simulator(tmp_path):
    from sim.scenario.runner import Ports, live_sim_args, write_configs
    from sim.scenario.scenario import load_scenario

    sc = load_scenario(None)
    sc.fleet = json.loads(json.dumps(sc.fleet))  # a copy: the defaults stay as they are
    sc.fleet.setdefault("formation", {})["target_distance_m"] = 1.25
    sc.fleet.setdefault("planner", {})["safety_distance_m"] = 0.8
    files = write_configs(sc, str(tmp_path), Ports.allocate(len(sc.vehicles)))
    args = live_sim_args(files, 9123, "127.0.0.1")
    opts = dict(zip(args[1::2], args[2::2], strict=False))
    assert args[0] == "--live" and opts["--live-port"] == "9123" and opts["--live-host"] == "127.0.0.1"
    assert float(opts["--live-target-distance-m"]) == 1.25
    assert float(opts["--live-safety-distance-m"]) == 0.8
    # the simulator's own parser takes them
    import argparse

    ap = argparse.ArgumentParser()
    live.add_arguments(ap)
    got = live.settings_from_args(ap.parse_args(args))
    assert (got.port, got.target_distance_m, got.safety_distance_m) == (9123, 1.25, 0.8)


def test_flightd_sim_refuses_a_bad_live_port_before_starting_anything(tmp_path, capsys):
    from sim.scenario.runner import main

    assert main(["--out", str(tmp_path / "run"), "--live", "--live-port", "70000"]) == 2
    err = capsys.readouterr().err
    assert "--live-port" in err and "70000" in err


# before the tests of the module's simulator fixture: it would keep running through this one
@pytest.mark.fullstack
def test_flightd_sim_live_serves_the_mission_as_it_flies(tmp_path):
    """``flightd sim --live``: a client connects during the default two-vehicle mission, sees
    the channels with their schemas, decodes FrameTransforms and SceneUpdates, and every decoded
    vehicle position agrees with the run's truth.csv (the simulator's truth, 50 Hz, interpolated
    at the transform's stamp) within 5 cm; the scene is drawn with the fleet's own settings."""
    from flightd.config import load_vehicle_config
    from sim.scenario.runner import read_truth

    lport = free_tcp_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "flightd.cli", "sim", "--out", str(out), "--duration", "3"),
            *("--live", "--live-port", str(lport)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines: list[str] = []
    pump = threading.Thread(
        target=lambda: lines.extend(line.rstrip("\n") for line in proc.stdout), daemon=True
    )
    pump.start()
    url = f"ws://127.0.0.1:{lport}"
    tfs: dict[str, list[tuple[float, tuple]]] = {}
    scenes: dict[str, list[dict]] = {}
    states: set[str] = set()

    async def watch() -> dict:
        async with LiveClient(url) as c:
            check_channels(c.channels, 2)
            await c.subscribe(["/tf", "/scene/static", "/scene/references", "/uav1/metrics", "/uav2/metrics"])
            deadline = time.monotonic() + 240.0
            async for topic, _ns, payload in c.messages():
                msg = c.decode(topic, payload)
                if topic == "/tf":
                    for child, t_s, p, _rot in transforms(msg):
                        tfs.setdefault(child, []).append((t_s, p))
                elif topic.endswith("/metrics"):
                    states.add(msg["mission_state"])
                else:
                    scenes.setdefault(topic, []).append(msg)
                # watched until both fly the formation: tracking, high, references drawn
                high = all(tfs.get(b) and tfs[b][-1][1][2] > 1.0 for b in ("uav1", "uav2"))
                if (
                    high
                    and "track" in states
                    and scenes.get("/scene/references")
                    and scenes.get("/scene/static")
                    and {"uav1/step", "uav2/step"}
                    <= {e["id"] for m in scenes["/scene/references"] for e in m["entities"]}
                ):
                    return c.channels
                assert time.monotonic() < deadline, f"mission not seen tracking; states {states}"
                assert proc.poll() is None, "\n".join(lines[-40:])

    try:
        wait_until(
            lambda: (
                any(line.startswith(f"[flightd sim] live view: {url}") for line in lines)
                or proc.poll() is not None
            ),
            120.0,
            interval_s=0.05,
            message="flightd sim never printed the live view's address",
        )
        assert proc.poll() is None, "\n".join(lines[-40:])
        asyncio.run(watch())
        rc = proc.wait(300.0)
    finally:
        if proc.poll() is None:
            proc.terminate()  # the runner stops its own children on SIGTERM
            proc.wait(120.0)
        pump.join(5.0)
    assert rc == 0, "\n".join(lines[-40:])

    # every decoded position is the simulator's truth at its stamp, through the takeoff too
    table, epoch = read_truth(str(out / "truth.csv"))
    assert epoch is not None
    for body in ("uav1", "uav2"):
        t, p, _q = table.bodies[body]
        rows = tfs[body]
        assert len(rows) > 50, body
        worst = 0.0
        for stamp_s, pos in rows:
            ts = stamp_s - epoch
            assert t[0] <= ts <= t[-1], f"{body}: a live pose at t={ts:.3f} s outside truth.csv"
            want = np.array([np.interp(ts, t, p[:, k]) for k in range(3)])
            worst = max(worst, float(np.linalg.norm(np.array(pos) - want)))
        assert worst < 0.05, f"{body}: live pose differs from truth.csv by {worst:.3f} m"
        zs = [pos[2] for _, pos in rows]
        assert min(zs) < 0.1 and max(zs) > 1.0, body  # seen on the ground and in the air
        assert tfs[f"{body}/level"] == rows

    # drawn with the fleet's settings, as the daemons load them from the run folder
    cfg = load_vehicle_config(str(out / "uav1.yaml"))
    static = {e["id"]: e for s in scenes["/scene/static"] for e in s["entities"]}
    size = static["uav1/safety"]["cylinders"][0]["size"]
    assert (size["x"], size["y"]) == pytest.approx((cfg.planner.safety_distance_m,) * 2)
    circle = static["formation/circle"]["lines"][0]["points"]
    radii = [math.hypot(q.get("x", 0.0), q.get("y", 0.0)) for q in circle]
    assert radii == pytest.approx([cfg.formation.target_distance_m] * len(radii))
    refs = {e["id"] for s in scenes["/scene/references"] for e in s["entities"]}
    assert refs == {"uav1/reference", "uav2/reference", "uav1/step", "uav2/step"}
    # the daemons' h* as published: horizontal arrows from their references, at most one
    # planning step of the planner's speed bound long
    h_max = cfg.planner.max_speed_m_s / cfg.planner.rate_hz
    arrows = [
        e["arrows"][0]
        for s in scenes["/scene/references"]
        for e in s["entities"]
        if e["id"].endswith("/step")
    ]
    assert arrows
    for a in arrows:
        rot = a["pose"]["orientation"]
        assert not (rot.get("x") or rot.get("y"))
        assert 0.0 < a.get("shaft_length", 0.0) + a.get("head_length", 0.0) <= math.sqrt(2.0) * h_max + 1e-9


@pytest.mark.fullstack
def test_channels_are_advertised_with_their_schemas(sim):
    async def run():
        async with LiveClient(sim.url) as c:
            assert c.ws.subprotocol in SUBPROTOCOLS
            return c.channels

    check_channels(asyncio.run(run()), len(STARTS))


class _Truth:
    """Mocap truth (noise-free in this config) by body, from the simulator's Zenoh stream."""

    def __init__(self):
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[float, np.ndarray]]] = {}

    def on_sample(self, s) -> None:
        body = str(s.key_expr).split("/")[1]
        pose = decode_pose_stamped(bytes(s.payload.to_bytes()))
        with self.lock:
            self.samples.setdefault(body, []).append((pose.stamp_s, np.array(pose.position_m)))

    def last_s(self, body: str) -> float:
        """Stamp s of the newest sample of ``body``; -inf before the first."""
        with self.lock:
            rows = self.samples.get(body)
            return rows[-1][0] if rows else float("-inf")

    def around(self, body: str, stamp_s: float) -> tuple[float, np.ndarray]:
        """(gap s, position) of the truth at ``stamp_s``: the samples either side of it,
        interpolated linearly. ``gap`` is the time between those two samples, so a sample the
        subscriber missed shows as a wider gap, not as a pose error; inf where ``stamp_s`` is not
        between two samples."""
        with self.lock:
            rows = list(self.samples.get(body, ()))
        stamps = [r[0] for r in rows]
        k = bisect.bisect_left(stamps, stamp_s)
        for j in (k - 1, k):  # a live frame of a mocap frame's instant has its stamp
            if 0 <= j < len(rows) and abs(stamps[j] - stamp_s) < 1e-4:
                return 0.0, rows[j][1]
        if k == 0 or k == len(rows):
            return float("inf"), np.full(3, np.nan)
        (t0, p0), (t1, p1) = rows[k - 1], rows[k]
        a = (stamp_s - t0) / (t1 - t0)
        return t1 - t0, p0 + a * (p1 - p0)


async def _takeoff(port: int) -> object:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    cfg.system_id = 245
    m = Mavsdk(cfg)
    await m.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await m.first_autopilot(timeout_s=20.0)
    assert system is not None, f"no autopilot on port {port}"
    telemetry = TelemetryAsync(system)  # keep it: dropping it destroys the plugin
    tel = telemetry._plugin
    deadline = time.monotonic() + 10.0
    while not tel.health().is_armable:
        assert time.monotonic() < deadline, "vehicle 1 never armable"
        await asyncio.sleep(0.05)
    action = ActionAsync(system)
    await action.set_takeoff_altitude(2.0)
    await action.arm()
    await action.takeoff()
    return m, telemetry, action


@pytest.mark.fullstack
def test_decoded_poses_match_truth_while_a_vehicle_takes_off(sim):
    from flightd.io.bus import Bus

    truth = _Truth()
    tfs: dict[str, list[tuple[float, tuple]]] = {}
    level_rot: list[dict] = []
    scenes: dict[str, list[dict]] = {}
    metrics: list[dict] = []

    async def run(bus) -> None:
        pub = bus.publisher(wire.state_key(1))

        async def daemon_state():
            # what a daemon publishes: its state with the reference p_d
            while True:
                st = wire.VehicleState(
                    vehicle_id=1,
                    stamp_s=time.time(),
                    mission_state="track",
                    position_m=[0.0, 0.0, 0.0],
                    velocity_m_s=[0.0, 0.0, 0.0],
                    q=[1.0, 0.0, 0.0, 0.0],
                    reference_m=REFERENCE,
                    step_m=STEP,
                )
                pub.put(wire.encode_state(st))
                await asyncio.sleep(0.05)

        feeder = asyncio.create_task(daemon_state())
        mav = None
        try:
            async with LiveClient(sim.url) as c:
                await c.subscribe(["/tf", "/uav1/metrics", "/scene/static", "/scene/references"])
                mav, *_plugins = await _takeoff(sim.mavlink_ports[0])
                deadline = time.monotonic() + 40.0
                climbing = False
                async for topic, _ns, payload in c.messages():
                    msg = c.decode(topic, payload)
                    if topic == "/tf":
                        for child, t_s, p, rot in transforms(msg):
                            tfs.setdefault(child, []).append((t_s, p))
                            if child.endswith("/level"):
                                level_rot.append(rot)
                    elif topic == "/uav1/metrics":
                        metrics.append(msg)
                    else:
                        scenes.setdefault(topic, []).append(msg)
                    up = [p[2] for _, p in tfs.get("uav1", [])]
                    climbing = bool(up) and up[-1] > 1.2
                    if climbing and scenes.get("/scene/references") and scenes.get("/scene/static"):
                        break
                    assert time.monotonic() < deadline, f"uav1 did not climb in the live view: z={up[-1:]}"
        finally:
            feeder.cancel()
            if mav is not None:
                mav.destroy()

    with Bus.open(zenoh_peer_config(free_tcp_port(), [sim.zenoh_port])) as bus:
        sub = bus.session.declare_subscriber("mocap/*/pose", truth.on_sample)
        asyncio.run(run(bus))
        # the truth of the last live frame's instant may still be on its way: wait for a sample
        # past it, so each live stamp has truth on both sides
        last_s = max(rows[-1][0] for rows in tfs.values())
        deadline = time.monotonic() + 5.0
        while not all(truth.last_s(b) > last_s for b in ("uav1", "uav2")):
            assert time.monotonic() < deadline, "the truth stream stopped before the live view's last frame"
            time.sleep(0.01)
        sub.undeclare()

    # every decoded vehicle position is the simulator's truth at that instant, also in the climb
    for body, start in zip(("uav1", "uav2"), STARTS, strict=True):
        rows = tfs[body]
        assert len(rows) > 20, body
        worst = 0.0
        for t_s, p in rows:
            # mocap is 100 Hz: two samples 10 ms apart bracket each live stamp. A sample this
            # subscriber lost on a loaded machine (Zenoh may drop a sample under congestion) widens the
            # bracket; up to 3 lost in a row keeps the interpolation far inside the bound.
            gap_s, q = truth.around(body, t_s)
            assert gap_s <= 0.041, f"{body}: no truth samples around {t_s} (gap {gap_s * 1e3:.1f} ms)"
            worst = max(worst, float(np.linalg.norm(np.array(p) - q)))
        assert worst < 0.05, f"{body}: live pose differs from truth by {worst:.3f} m"
        if body == "uav2":
            assert rows[-1][1] == pytest.approx(start, abs=1e-6)
    zs = [p[2] for _, p in tfs["uav1"]]
    assert min(zs) < 0.1 and max(zs) > 1.2  # the comparison covered the motion

    # the level frames: the vehicle's position, no attitude (the safety discs stay horizontal)
    assert set(tfs) == {"uav1", "uav1/level", "uav2", "uav2/level", "target"}
    for body in ("uav1", "uav2"):
        assert tfs[f"{body}/level"] == tfs[body]
    assert all(r.get("w") == 1.0 and not (r.get("x") or r.get("y") or r.get("z")) for r in level_rot)

    # SceneUpdates decoded with the advertised schema: the reference where the daemon's state
    # put it; the frame-locked body model with its arrow, the safety disc of diameter c on the
    # level frame, the target's body, route and the formation circle
    refs = [entity_positions(s).get("uav1/reference") for s in scenes["/scene/references"]]
    assert refs[-1][0] == pytest.approx(REFERENCE)
    # h* as an arrow from the reference, along the step, as long as the step
    step = {e["id"]: e for e in scenes["/scene/references"][-1]["entities"]}["uav1/step"]
    assert step["frame_id"] == "world" and "uav2/step" not in {
        e["id"] for e in scenes["/scene/references"][-1]["entities"]
    }
    arrow = step["arrows"][0]
    pos = arrow["pose"]["position"]
    assert [pos.get(k, 0.0) for k in "xyz"] == pytest.approx(REFERENCE)
    rot = arrow["pose"]["orientation"]
    yaw = 2.0 * math.atan2(rot.get("z", 0.0), rot.get("w", 0.0))
    assert yaw == pytest.approx(math.atan2(STEP[1], STEP[0]))
    assert not (rot.get("x") or rot.get("y"))
    length = arrow.get("shaft_length", 0.0) + arrow.get("head_length", 0.0)
    assert length == pytest.approx(math.hypot(*STEP))
    static = {e["id"]: e for s in scenes["/scene/static"] for e in s["entities"]}
    assert {"uav1/body", "uav2/body", "uav1/safety", "uav2/safety", "target/body", "formation/circle"} <= set(
        static
    )
    assert static["uav1/body"]["frame_id"] == "uav1" and static["uav1/body"].get("frame_locked")
    assert static["uav1/body"]["arrows"] and static["target/body"]["frame_id"] == "target"
    disc = static["uav2/safety"]
    assert disc["frame_id"] == "uav2/level" and disc.get("frame_locked")
    size = disc["cylinders"][0]["size"]
    assert (size["x"], size["y"]) == pytest.approx((live.DEFAULT_SAFETY_DISTANCE_M,) * 2)
    route = [(p.get("x", 0.0), p.get("y", 0.0)) for p in static["target/path"]["lines"][0]["points"]]
    closed = [*TARGET["waypoints_m"], TARGET["waypoints_m"][0]]  # a loop: back to the start
    assert [c for pt in route for c in pt] == pytest.approx([c for w in closed for c in w[:2]])
    assert metrics[-1]["mission_state"] == "track"
    assert metrics[-1]["reference_error_m"] == pytest.approx(
        float(np.linalg.norm(np.array(tfs["uav1"][-1][1]) - REFERENCE)), abs=0.2
    )


def test_the_shipped_layout_plots_only_fields_the_view_publishes():
    import json
    import pathlib
    import re

    layout = json.loads((pathlib.Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    fields = {"/fleet/metrics": set(live.FLEET_METRICS_SCHEMA["properties"])}
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]
    assert len(paths) > 20
    for path in paths:
        topic, field = path.split(".", 1)
        allowed = fields.get(topic) or (
            set(live.VEHICLE_METRICS_SCHEMA["properties"])
            if re.fullmatch(r"/uav\d+/metrics", topic)
            else set()
        )
        assert field in allowed, path
    shown = set(layout["configById"]["3D!live"]["topics"])
    assert shown == {"/scene/static", "/scene/references", "/scene/trails"}
    assert layout["configById"]["3D!live"]["followTf"] == "world"
