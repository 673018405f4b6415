"""``mission.mcap``: one MCAP file of a whole ``flightd sim`` run, for Foxglove and any MCAP reader.

Runs on the runner's main thread, after the flight.

Contents (every channel JSON with a JSON schema; see ``docs/flight-log-foxglove.md``):

- every record of every daemon's flight logs, under ``/uav<id>`` (``/uav1/state``,
  ``/uav1/tf``, ``/uav1/scene``, ...), with the schema it has in the flight log; a vehicle's
  ``/tf`` places frame ``uav<id>`` where the vehicle measured itself;
- the simulator's truth: ``/truth/tf`` (foxglove.FrameTransforms, world → ``truth/uav<id>``
  and world → ``truth/target``, at :data:`TRUTH_TF_HZ`) and ``/truth/scene``
  (foxglove.SceneUpdate at :data:`TRUTH_SCENE_HZ`: a body model locked to each vehicle's
  truth frame, the target with the formation circle around it, and each body's trail).

Log times are Unix nanoseconds: the flight logs' own, and the truth's ``epoch + t_s``.
"""

from __future__ import annotations

import math

import numpy as np
from mcap.writer import CompressionType, Writer

from flightd.io import foxglove_schemas as fx
from flightd.io.flightlog import encode_json, read_messages, schema_for

MISSION_LOG = "mission.mcap"
TRUTH_TF_HZ = 25.0
TRUTH_SCENE_HZ = 1.0
#: seconds of trail drawn behind each body
TRAIL_S = 20.0
#: points per second of a trail
TRAIL_HZ = 5.0

_VEHICLE_RGBA = (0.15, 0.45, 0.95, 1.0)
_FRONT_RGBA = (0.95, 0.2, 0.2, 1.0)
_TARGET_RGBA = (1.0, 0.55, 0.0, 0.9)
_CIRCLE_RGBA = (1.0, 0.85, 0.2, 0.8)
_TRAIL_RGBA = {"target": (1.0, 0.55, 0.0, 0.7)}
_DEFAULT_TRAIL_RGBA = (0.3, 0.7, 1.0, 0.7)
_LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)


def truth_frame(body: str) -> str:
    """The frame of a truth body (``uav1``, ``target``) in the mission log."""
    return f"truth/{body}"


class _Out:
    """One MCAP writer with schemas and channels registered on first use."""

    def __init__(self, f, scenario: str):
        self.w = Writer(f, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="flightd sim")
        self.w.add_metadata("mission", {"scenario": scenario, "world_frame": "world (ENU)"})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def channel(self, topic: str, schema_name: str, schema_data: bytes) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self.w.register_schema(name=schema_name, encoding="jsonschema", data=schema_data)
                self._schemas[schema_name] = sid
            cid = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
            self.counts[topic] = 0
        return cid

    def add(self, topic: str, cid: int, t_ns: int, data: bytes) -> None:
        seq = self.counts[topic]
        self.counts[topic] = seq + 1
        self.w.add_message(channel_id=cid, log_time=t_ns, publish_time=t_ns, data=data, sequence=seq)


def _vehicle_model(t_ns: int, body: str, label: str) -> dict:
    """A quadrotor drawn in its own frame (FLU): an X of two arms, a hub, a front arrow."""
    arm = (0.45, 0.04, 0.02)
    return fx.entity(
        t_ns,
        truth_frame(body),
        f"model/{body}",
        frame_locked=True,
        cubes=[
            fx.cube((0, 0, 0), arm, _VEHICLE_RGBA, fx.yaw_quat(math.pi / 4)),
            fx.cube((0, 0, 0), arm, _VEHICLE_RGBA, fx.yaw_quat(-math.pi / 4)),
            fx.cube((0, 0, 0), (0.1, 0.1, 0.05), _VEHICLE_RGBA),
        ],
        arrows=[fx.arrow((0, 0, 0), fx.IDENTITY, 0.35, _FRONT_RGBA)],
        texts=[fx.text((0, 0, 0.25), label, _LABEL_RGBA)],
    )


def _target_model(t_ns: int, radius_m: float) -> dict:
    """The ground target and, around it at the formation radius, the circle the fleet flies."""
    n = 72
    circle = [
        (radius_m * math.cos(2 * math.pi * k / n), radius_m * math.sin(2 * math.pi * k / n), 0.0)
        for k in range(n + 1)
    ]
    return fx.entity(
        t_ns,
        truth_frame("target"),
        "model/target",
        frame_locked=True,
        cylinders=[fx.cylinder((0, 0, 0.05), 0.4, 0.1, _TARGET_RGBA)],
        lines=[fx.line_strip(circle, 0.02, _CIRCLE_RGBA)],
        texts=[fx.text((0, 0, 0.3), "target", _LABEL_RGBA)],
    )


def _truth_records(table, epoch_s: float, radius_m: float):
    """``(topic, schema name, t_ns, message)`` of the truth, in time order per topic."""
    bodies = {b: v for b, v in table.bodies.items() if len(v[0])}
    if not bodies:
        return
    # resample every body at the tf times (rows of one tick share t_s, but bodies may differ)
    t_end = min(float(v[0][-1]) for v in bodies.values())
    t_start = max(float(v[0][0]) for v in bodies.values())
    if not t_end >= t_start:
        return
    step = 1.0 / TRUTH_TF_HZ
    times = np.arange(t_start, t_end + 1e-9, step)
    idx = {b: np.clip(np.searchsorted(v[0], times), 0, len(v[0]) - 1) for b, v in bodies.items()}
    scene_every = max(1, round(TRUTH_TF_HZ / TRUTH_SCENE_HZ))
    trail_every = max(1, round(TRUTH_TF_HZ / TRAIL_HZ))
    trail_len = int(TRAIL_S * TRAIL_HZ)
    for k, t_s in enumerate(times):
        t_ns = round((epoch_s + float(t_s)) * 1e9)
        tfs = []
        for b, (_, p, q) in bodies.items():
            i = idx[b][k]
            tfs.append(fx.frame_transform(t_ns, fx.WORLD_FRAME, truth_frame(b), p[i], q[i]))
        yield "/truth/tf", "foxglove.FrameTransforms", t_ns, fx.frame_transforms(tfs)
        if k % scene_every == 0:
            ents = [_vehicle_model(t_ns, b, b) for b in bodies if b != "target"]
            if "target" in bodies:
                ents.append(_target_model(t_ns, radius_m))
            for b, (_, p, _q) in bodies.items():
                sel = idx[b][max(0, k - trail_len * trail_every) : k + 1 : trail_every]
                if len(sel) >= 2:
                    ents.append(
                        fx.entity(
                            t_ns,
                            fx.WORLD_FRAME,
                            f"trail/{b}",
                            lines=[fx.line_strip(p[sel], 0.015, _TRAIL_RGBA.get(b, _DEFAULT_TRAIL_RGBA))],
                        )
                    )
            yield "/truth/scene", "foxglove.SceneUpdate", t_ns, fx.scene_update(ents)


def write_mission_log(
    path: str,
    flight_logs: dict[int, list[str]],
    table,
    epoch_s: float,
    target_distance_m: float,
    *,
    scenario: str = "",
) -> dict[str, int]:
    """Write ``path`` from the flight logs (vehicle id → MCAP paths, in flight order; cut files
    are read up to the cut) and the truth ``table`` (:class:`sim.scenario.metrics.TruthTable`,
    its t_s = 0 at Unix time ``epoch_s``). Returns the message count per topic."""
    records: list[tuple[int, str, str, bytes]] = []
    for vid, paths in flight_logs.items():
        for p in paths:
            for topic, t_ns, msg in read_messages(p):
                records.append((t_ns, f"/uav{int(vid)}{topic}", topic, encode_json(msg)))
    truth_schema = {}
    for topic, name, t_ns, msg in _truth_records(table, epoch_s, target_distance_m):
        truth_schema[topic] = name
        records.append((t_ns, topic, "", encode_json(msg)))
    records.sort(key=lambda r: r[0])
    with open(path, "wb") as f:
        out = _Out(f, scenario)
        for t_ns, topic, source_topic, data in records:
            if source_topic:
                name, sdata = schema_for(source_topic)
            else:
                name = truth_schema[topic]
                sdata = fx.schema_bytes(name)
            out.add(topic, out.channel(topic, name, sdata), t_ns, data)
        out.w.finish()
    return out.counts
