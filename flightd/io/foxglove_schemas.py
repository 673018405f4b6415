"""Foxglove's well-known message schemas as JSON: the schema texts and builders of the messages.

Runs in the caller's thread (pure functions, no I/O after the first schema read).

The files in ``flightd/io/foxglove_jsonschema/`` (``FrameTransform.json``, ``FrameTransforms.json``,
``PoseInFrame.json``, ``SceneUpdate.json``) are Foxglove's published JSON schemas, unchanged, as
generated in the foxglove-sdk repository (``schemas/jsonschema/``) and shipped in the
``@foxglove/schemas`` package (version 2.1.0). They are schema definitions (data), used under the
MIT licence of that project: Copyright (c) Foxglove Technologies Inc.; see ``LICENSE`` in the
same folder. Foxglove recognises a channel as a well-known type by its schema name (the
schema's ``title``, e.g. ``foxglove.FrameTransform``) with schema encoding ``jsonschema`` and
message encoding ``json``, so the flight log draws in the 3D panel without the foxglove SDK on
the vehicle.

Frames: ``world`` is the ENU world frame, ``uav<id>`` a vehicle's FLU body frame (x forward,
y left, z up: Foxglove's own convention). Quaternions here are flightd's ``[w, x, y, z]``;
Foxglove's ``{x, y, z, w}`` is built only in this module. Times are integer nanoseconds since
the Unix epoch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from functools import cache
from importlib import resources

#: the ENU world frame
WORLD_FRAME = "world"
#: published schema names this module can build messages for (file stem after ``foxglove.``)
SCHEMA_NAMES = (
    "foxglove.FrameTransform",
    "foxglove.FrameTransforms",
    "foxglove.PoseInFrame",
    "foxglove.SceneUpdate",
)

RGBA = tuple[float, float, float, float]


def vehicle_frame(vehicle_id: int) -> str:
    """The body frame name of vehicle ``vehicle_id``: ``uav<id>``."""
    return f"uav{int(vehicle_id)}"


@cache
def schema(name: str) -> dict:
    """The published JSON schema of ``name`` (one of :data:`SCHEMA_NAMES`), parsed."""
    if name not in SCHEMA_NAMES:
        raise KeyError(f"no shipped Foxglove schema {name!r} (shipped: {', '.join(SCHEMA_NAMES)})")
    stem = name.split(".", 1)[1]
    text = resources.files(__package__).joinpath("foxglove_jsonschema", f"{stem}.json").read_text("utf-8")
    return json.loads(text)


@cache
def schema_bytes(name: str) -> bytes:
    """The schema of ``name`` as compact JSON bytes (what an MCAP schema record carries)."""
    return json.dumps(schema(name), separators=(",", ":")).encode("utf-8")


# ---- building blocks --------------------------------------------------------------------------


def stamp(t_ns: int) -> dict:
    """``{"sec", "nsec"}`` of ``t_ns`` (int ns since the epoch, >= 0)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def vec3(p: Sequence[float]) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def quat(q_wxyz: Sequence[float]) -> dict:
    """Foxglove's quaternion from flightd's ``[w, x, y, z]``."""
    return {"x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3]), "w": float(q_wxyz[0])}


def yaw_quat(yaw_rad: float) -> tuple[float, float, float, float]:
    """``[w, x, y, z]`` of a rotation by ``yaw_rad`` about ENU z (0 = facing east)."""
    h = 0.5 * float(yaw_rad)
    return (math.cos(h), 0.0, 0.0, math.sin(h))


IDENTITY = (1.0, 0.0, 0.0, 0.0)


def pose(position_m: Sequence[float], q_wxyz: Sequence[float] = IDENTITY) -> dict:
    return {"position": vec3(position_m), "orientation": quat(q_wxyz)}


def color(rgba: RGBA) -> dict:
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


# ---- messages -------------------------------------------------------------------------------


def frame_transform(
    t_ns: int, parent: str, child: str, position_m: Sequence[float], q_wxyz: Sequence[float]
) -> dict:
    """foxglove.FrameTransform: ``child``'s origin at ``position_m`` and attitude ``q_wxyz``
    (child → parent) in ``parent``."""
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": vec3(position_m),
        "rotation": quat(q_wxyz),
    }


def frame_transforms(transforms: Iterable[dict]) -> dict:
    """foxglove.FrameTransforms of :func:`frame_transform` messages."""
    return {"transforms": list(transforms)}


def pose_in_frame(t_ns: int, frame_id: str, position_m: Sequence[float], q_wxyz: Sequence[float]) -> dict:
    """foxglove.PoseInFrame (drawn as an arrow along the pose's x axis)."""
    return {"timestamp": stamp(t_ns), "frame_id": frame_id, "pose": pose(position_m, q_wxyz)}


def sphere(position_m: Sequence[float], diameter_m: float, rgba: RGBA) -> dict:
    d = float(diameter_m)
    return {"pose": pose(position_m), "size": {"x": d, "y": d, "z": d}, "color": color(rgba)}


def cube(position_m: Sequence[float], size_m: Sequence[float], rgba: RGBA, q_wxyz=IDENTITY) -> dict:
    return {"pose": pose(position_m, q_wxyz), "size": vec3(size_m), "color": color(rgba)}


def cylinder(position_m: Sequence[float], diameter_m: float, height_m: float, rgba: RGBA) -> dict:
    d = float(diameter_m)
    return {
        "pose": pose(position_m),
        "size": {"x": d, "y": d, "z": float(height_m)},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": color(rgba),
    }


def arrow(position_m: Sequence[float], q_wxyz: Sequence[float], length_m: float, rgba: RGBA) -> dict:
    """An arrow from ``position_m`` along the x axis of ``q_wxyz``."""
    L = float(length_m)
    return {
        "pose": pose(position_m, q_wxyz),
        "shaft_length": 0.7 * L,
        "shaft_diameter": 0.08 * L,
        "head_length": 0.3 * L,
        "head_diameter": 0.2 * L,
        "color": color(rgba),
    }


def line_strip(points_m: Iterable[Sequence[float]], thickness_m: float, rgba: RGBA) -> dict:
    """A polyline through ``points_m`` (in the entity's frame), ``thickness_m`` wide."""
    return {
        "type": 0,  # LINE_STRIP
        "pose": pose((0.0, 0.0, 0.0)),
        "thickness": float(thickness_m),
        "scale_invariant": False,
        "points": [vec3(p) for p in points_m],
        "color": color(rgba),
        "colors": [],
        "indices": [],
    }


def text(position_m: Sequence[float], label: str, rgba: RGBA, font_size: float = 14.0) -> dict:
    """A screen-facing label of constant pixel size."""
    return {
        "pose": pose(position_m),
        "billboard": True,
        "font_size": float(font_size),
        "scale_invariant": True,
        "color": color(rgba),
        "text": str(label),
    }


def entity(
    t_ns: int,
    frame_id: str,
    entity_id: str,
    *,
    lifetime_s: float = 0.0,
    frame_locked: bool = False,
    arrows: Sequence[dict] = (),
    cubes: Sequence[dict] = (),
    spheres: Sequence[dict] = (),
    cylinders: Sequence[dict] = (),
    lines: Sequence[dict] = (),
    texts: Sequence[dict] = (),
) -> dict:
    """foxglove.SceneEntity (every field the schema requires). ``lifetime_s`` 0: until replaced."""
    sec, frac = divmod(float(lifetime_s), 1.0)
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": int(sec), "nsec": int(frac * 1e9)},
        "frame_locked": bool(frame_locked),
        "metadata": [],
        "arrows": list(arrows),
        "cubes": list(cubes),
        "spheres": list(spheres),
        "cylinders": list(cylinders),
        "lines": list(lines),
        "triangles": [],
        "texts": list(texts),
        "models": [],
    }


def scene_update(entities: Iterable[dict], deletions: Iterable[dict] = ()) -> dict:
    """foxglove.SceneUpdate of :func:`entity` messages."""
    return {"deletions": list(deletions), "entities": list(entities)}
