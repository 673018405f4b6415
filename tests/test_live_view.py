"""The simulator's live view (``flightd-sim --live``, :mod:`sim.live`) seen by a real WebSocket
client: channels advertised with their schemas, FrameTransform and SceneUpdate decoded with the
schemas the server advertises, vehicle poses equal to the simulator's truth while one vehicle
takes off under MAVSDK, a daemon's reference drawn where its state message puts it."""

from __future__ import annotations

import asyncio
import base64
import bisect
import math
import threading
import time

import numpy as np
import pytest

from flightd.io import wire
from flightd.io.cdr import decode_pose_stamped
from sim import live
from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config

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


@pytest.mark.fullstack
def test_channels_are_advertised_with_their_schemas(sim):
    from google.protobuf import descriptor_pb2

    async def run():
        async with LiveClient(sim.url) as c:
            assert c.ws.subprotocol in SUBPROTOCOLS
            return c.channels

    channels = asyncio.run(run())
    expected = {f"/uav{i}/{leaf}" for i in (1, 2) for leaf in ("tf", "metrics")} | {
        "/target/tf",
        "/fleet/metrics",
        "/scene/bodies",
        "/scene/references",
        "/scene/safety",
        "/scene/trails",
        "/scene/target",
    }
    assert set(channels) == expected
    for topic, ch in channels.items():
        if topic.endswith("/tf") or topic.startswith("/scene/"):
            name = "foxglove.FrameTransform" if topic.endswith("/tf") else "foxglove.SceneUpdate"
            assert (ch.encoding, ch.schema_name, ch.schema_encoding) == ("protobuf", name, "protobuf"), topic
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch.schema))
            declared = {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
            assert name in declared, (topic, declared)
        else:
            assert (ch.encoding, ch.schema_encoding) == ("json", "jsonschema"), topic
            import json

            props = json.loads(ch.schema)["properties"]
            want = live.FLEET_METRICS_SCHEMA if topic == "/fleet/metrics" else live.VEHICLE_METRICS_SCHEMA
            assert set(props) == set(want["properties"]), topic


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

    def at(self, body: str, stamp_s: float) -> tuple[float, np.ndarray]:
        """(|stamp difference| s, position) of the sample nearest ``stamp_s``."""
        with self.lock:
            rows = list(self.samples.get(body, ()))
        stamps = [r[0] for r in rows]
        k = bisect.bisect_left(stamps, stamp_s)
        best = min((r for r in rows[max(0, k - 1) : k + 1]), key=lambda r: abs(r[0] - stamp_s))
        return abs(best[0] - stamp_s), best[1]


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
    tfs: dict[str, list[tuple[float, tuple]]] = {"uav1": [], "uav2": []}
    scenes: dict[str, list[dict]] = {}
    metrics: list[dict] = []

    def stamp(d: dict) -> float:
        # protobuf JSON form of a Timestamp: RFC 3339 with nanoseconds, UTC
        import datetime as dt

        text = d["timestamp"]
        head, frac = text.rstrip("Z").split(".")
        base = dt.datetime.fromisoformat(head).replace(tzinfo=dt.UTC).timestamp()
        return base + float("0." + frac)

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
                )
                pub.put(wire.encode_state(st))
                await asyncio.sleep(0.05)

        feeder = asyncio.create_task(daemon_state())
        mav = None
        try:
            async with LiveClient(sim.url) as c:
                await c.subscribe(
                    [
                        "/uav1/tf",
                        "/uav2/tf",
                        "/uav1/metrics",
                        "/scene/safety",
                        "/scene/references",
                        "/scene/bodies",
                    ]
                )
                mav, *_plugins = await _takeoff(sim.mavlink_ports[0])
                deadline = time.monotonic() + 40.0
                climbing = False
                async for topic, _ns, payload in c.messages():
                    msg = c.decode(topic, payload)
                    if topic.endswith("/tf"):
                        tfs[msg["child_frame_id"]].append((stamp(msg), translation(msg)))
                    elif topic == "/uav1/metrics":
                        metrics.append(msg)
                    else:
                        scenes.setdefault(topic, []).append(msg)
                    up = [p[2] for _, p in tfs["uav1"]]
                    climbing = bool(up) and up[-1] > 1.2
                    if climbing and scenes.get("/scene/references") and scenes.get("/scene/bodies"):
                        break
                    assert time.monotonic() < deadline, f"uav1 did not climb in the live view: z={up[-1:]}"
        finally:
            feeder.cancel()
            if mav is not None:
                mav.destroy()

    with Bus.open(zenoh_peer_config(free_tcp_port(), [sim.zenoh_port])) as bus:
        sub = bus.session.declare_subscriber("mocap/*/pose", truth.on_sample)
        asyncio.run(run(bus))
        sub.undeclare()

    # every decoded vehicle position is the simulator's truth at that instant, also in the climb
    for body, start in zip(("uav1", "uav2"), STARTS, strict=True):
        rows = tfs[body]
        assert len(rows) > 20, body
        worst = 0.0
        for t_s, p in rows:
            dt_s, q = truth.at(body, t_s)
            assert dt_s < 0.006, f"{body}: no truth sample within 6 ms of {t_s}"
            worst = max(worst, float(np.linalg.norm(np.array(p) - q)))
        assert worst < 0.05, f"{body}: live pose differs from truth by {worst:.3f} m"
        if body == "uav2":
            assert rows[-1][1] == pytest.approx(start, abs=1e-6)
    zs = [p[2] for _, p in tfs["uav1"]]
    assert min(zs) < 0.1 and max(zs) > 1.2  # the comparison covered the motion

    # SceneUpdates decoded with the advertised schema: safety discs under the vehicles, the
    # reference where the daemon's state put it, the frame-locked body model with its arrow
    last_tf = {b: dict(rows) for b, rows in tfs.items()}
    checked = 0
    for scene in scenes["/scene/safety"]:
        for ident, pts in entity_positions(scene).items():
            body = ident.split("/")[0]
            t_s = stamp(scene["entities"][0])
            if t_s in last_tf[body]:
                assert pts[0] == pytest.approx(last_tf[body][t_s], abs=1e-9)
                checked += 1
    assert checked > 10
    refs = [entity_positions(s).get("uav1/reference") for s in scenes["/scene/references"]]
    assert refs[-1][0] == pytest.approx(REFERENCE)
    bodies = {e["id"]: e for s in scenes["/scene/bodies"] for e in s["entities"]}
    assert bodies["uav1/body"]["frame_id"] == "uav1" and bodies["uav1/body"].get("frame_locked")
    assert bodies["uav1/body"]["arrows"] and bodies["target/body"]["frame_id"] == "target"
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
    assert shown == {"/scene/bodies", "/scene/references", "/scene/safety", "/scene/trails", "/scene/target"}
    assert layout["configById"]["3D!live"]["followTf"] == "world"
