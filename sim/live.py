"""The simulator's live view for the Foxglove app: ``flightd-sim --live [--live-port 8765]``.

Threads: :meth:`LiveView.tick` runs on the simulator's real-time loop thread, after a physics
step; it returns at once unless a publication is due and a client subscribes to something. The
daemons' state messages (``flightd/<id>/state``) wait in Zenoh's own queue and are drained on
the loop thread when the view draws them. The WebSocket server (foxglove-sdk) runs on the sdk's
own threads.

What it serves, frames ENU, fixed frame ``world`` (topics in ``docs/live-view.md``): one
FrameTransforms message on ``/tf`` with every frame (``world`` -> ``uav<sysid>``, the vehicle's
pose; ``world`` -> ``uav<sysid>/level``, its position without its attitude; ``world`` ->
``target``); SceneUpdates for the body models (arms and a front arrow), the safety-distance
discs, the target, its route and the formation circle (all locked to their frames, so they move
with ``/tf`` and are re-sent only for clients that join late), the daemons' references p_d,
their planners' steps h* (arrows, with the references) and the trails; JSON scalar channels
per vehicle and for the fleet, for plots. Each stream has its rate: ``rate_hz`` for ``/tf``;
:data:`SCALAR_HZ` for the references, the steps and the scalars; :data:`SLOW_HZ` for the
trails; :data:`STATIC_HZ` for the frame-locked scene.

The simulator does not know the daemons' formation settings: the circle radius and the safety
distance come from the command line (``flightd sim --live`` passes the fleet's); the circle is
drawn at the mean height of the references heard, else at :data:`DEFAULT_ALTITUDE_M`.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from flightd.errors import DecodeError
from flightd.io import wire

log = logging.getLogger(__name__)

#: references p_d, per-vehicle and fleet scalars (plots) [Hz]
SCALAR_HZ = 10.0
#: trails (sampled and sent), and a random-walk target's path [Hz]
SLOW_HZ = 5.0
#: the frame-locked scene: bodies, discs, target, route, circle (re-sent for late clients) [Hz]
STATIC_HZ = 1.0
#: daemon states queued between two drains (the newest per vehicle is kept)
STATE_QUEUE = 256
#: the formation circle is rebuilt when its drawing height moves by more than this [m]
CIRCLE_REBUILD_M = 0.01
#: flightd's defaults (``formation.target_distance_m``, ``planner.safety_distance_m``,
#: ``formation.altitude_m``), used when the command line gives none
DEFAULT_TARGET_DISTANCE_M = 1.5
DEFAULT_SAFETY_DISTANCE_M = 1.0
DEFAULT_ALTITUDE_M = 1.5
#: drawing size of the body model (centre to rotor) [m]; not a physical parameter
ARM_LENGTH_M = 0.25
#: a reference older than this is no longer drawn [s]
REFERENCE_STALE_S = 1.0
#: a step h* shorter than this is not drawn (no direction to show) [m]
STEP_MIN_M = 1e-4
#: the step arrow's head: at most this long [m], and at most this fraction of the arrow
STEP_HEAD_M = 0.05
STEP_HEAD_FRACTION = 0.4
CIRCLE_POINTS = 72

_COLOURS = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]  # fmt: skip

VEHICLE_METRICS_SCHEMA = {
    "type": "object",
    "title": "flightd.sim.VehicleMetrics",
    "properties": {
        "t_s": {"type": "number", "description": "simulation time [s]"},
        "distance_to_target_m": {"type": "number", "description": "horizontal distance to the target"},
        "target_distance_error_m": {"type": "number", "description": "distance to target - radius"},
        "spacing_error_deg": {
            "type": "number",
            "description": "gap to the next vehicle counter-clockwise around the target - 360/n",
        },
        "heading_error_deg": {
            "type": "number",
            "description": "body x axis (horizontal) vs the bearing to the target, absolute",
        },
        "thrust_norm": {"type": "number", "description": "collective thrust / max thrust, 0..1"},
        "tilt_deg": {"type": "number"},
        "altitude_m": {"type": "number", "description": "ENU z"},
        "speed_m_s": {"type": "number"},
        "reference_error_m": {"type": "number", "description": "|p - p_d| (daemon's reference heard)"},
        "autopilot_mode": {"type": "string"},
        "armed": {"type": "boolean"},
        "mission_state": {"type": "string", "description": "the daemon's mission state ('' if unheard)"},
    },
}

FLEET_METRICS_SCHEMA = {
    "type": "object",
    "title": "flightd.sim.FleetMetrics",
    "properties": {
        "t_s": {"type": "number"},
        "vehicles": {"type": "integer"},
        "spacing_error_max_deg": {"type": "number"},
        "min_separation_m": {"type": "number", "description": "smallest 3-D distance of two vehicles"},
        "states_heard": {"type": "integer", "description": "vehicles whose daemon state is fresh"},
    },
}


# ----- pure geometry ---------------------------------------------------------------------------


def heading_error_deg(p_m: np.ndarray, q: np.ndarray, target_m: np.ndarray) -> float:
    """Absolute angle [deg] between the body x axis projected on the plane and the bearing to the
    target. ``p_m``, ``target_m``: (3,) ENU; ``q``: (4,) ``[w, x, y, z]`` body->world."""
    w, x, y, z = (float(v) for v in q)
    fx, fy = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)
    bearing = math.atan2(target_m[1] - p_m[1], target_m[0] - p_m[0])
    err = (math.atan2(fy, fx) - bearing + math.pi) % (2.0 * math.pi) - math.pi
    return abs(math.degrees(err))


def spacing_errors_deg(bearings_rad: np.ndarray) -> np.ndarray:
    """(n,) per vehicle: its angular gap to the next vehicle counter-clockwise around the target
    minus ``360/n`` [deg]; zeros for fewer than two vehicles. ``bearings_rad``: (n,) seen from
    the target, ENU."""
    n = len(bearings_rad)
    if n < 2:
        return np.zeros(n)
    order = np.argsort(bearings_rad)
    s = bearings_rad[order]
    gaps = np.diff(np.append(s, s[0] + 2.0 * math.pi))
    out = np.empty(n)
    out[order] = np.degrees(gaps - 2.0 * math.pi / n)
    return out


def circle_xy(radius_m: float, n: int = CIRCLE_POINTS) -> np.ndarray:
    """(n, 2) points of a circle of ``radius_m`` around the origin (closed by a line loop)."""
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return radius_m * np.column_stack((np.cos(a), np.sin(a)))


# ----- settings ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LiveSettings:
    """``host``/``port``: where the WebSocket server listens (port 0: any free port).
    ``rate_hz``: the frame transforms (poses). ``trail_s``: trail length [s].
    ``target_distance_m``: formation circle radius; ``safety_distance_m``: disc diameter (two
    discs overlap exactly when two vehicles are closer than it)."""

    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 20.0
    trail_s: float = 30.0
    target_distance_m: float = DEFAULT_TARGET_DISTANCE_M
    safety_distance_m: float = DEFAULT_SAFETY_DISTANCE_M
    state_prefix: str = wire.DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if not 0 <= int(self.port) <= 65535:
            raise ValueError(f"live port must be in 0..65535, got {self.port}")
        for name in ("rate_hz", "trail_s", "target_distance_m", "safety_distance_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"live {name} must be a positive number, got {v!r}")
        if self.rate_hz > 100:
            raise ValueError(f"live rate_hz must be at most 100, got {self.rate_hz:g}")


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The ``--live*`` options of ``flightd-sim``."""
    g = ap.add_argument_group("live view (Foxglove WebSocket, see docs/live-view.md)")
    g.add_argument("--live", action="store_true", help="serve the live view to the Foxglove app")
    g.add_argument("--live-port", type=int, default=8765, help="WebSocket port (default 8765; 0: any)")
    g.add_argument("--live-host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    g.add_argument(
        "--live-rate-hz", type=float, default=20.0, help="frame transform (pose) rate (default 20)"
    )
    g.add_argument(
        "--live-target-distance-m",
        type=float,
        default=DEFAULT_TARGET_DISTANCE_M,
        help=f"formation circle radius to draw (default {DEFAULT_TARGET_DISTANCE_M:g})",
    )
    g.add_argument(
        "--live-safety-distance-m",
        type=float,
        default=DEFAULT_SAFETY_DISTANCE_M,
        help=f"safety distance c, drawn as discs of diameter c (default {DEFAULT_SAFETY_DISTANCE_M:g})",
    )


def settings_from_args(args: argparse.Namespace) -> LiveSettings | None:
    """The settings the ``--live*`` options ask for, or None without ``--live``; ValueError on
    a bad value."""
    if not args.live:
        return None
    return LiveSettings(
        host=args.live_host,
        port=args.live_port,
        rate_hz=args.live_rate_hz,
        target_distance_m=args.live_target_distance_m,
        safety_distance_m=args.live_safety_distance_m,
    )


# ----- the view ----------------------------------------------------------------------------------


class _Track:
    """Per vehicle: its metrics channel, trail (Point3 messages, built once per sample), cached
    body-model primitives and the last daemon state heard."""

    def __init__(self, wv, colour, trail_len: int, fg, ctx):
        self.wv = wv
        self.sysid = wv.cfg.sysid
        self.frame = wv.cfg.body
        self.level_frame = f"{self.frame}/level"
        self.colour = colour
        self.trail: deque = deque(maxlen=trail_len)
        self.metrics = fg.Channel(f"/{self.frame}/metrics", schema=VEHICLE_METRICS_SCHEMA, context=ctx)
        self.state: wire.VehicleState | None = None
        self.state_recv_s = -math.inf
        self.body_prims: dict = {}
        self.safety_prims: dict = {}


class LiveView:
    """Serves the world ``world`` (a :class:`sim.world.World`) to Foxglove clients.

    :meth:`start` opens the server (raises RuntimeError naming the address when it cannot
    listen) and, when the world has a Zenoh session, subscribes to the daemons' states. Call
    :meth:`tick` after every physics step and :meth:`close` before the world closes its Zenoh
    session.
    """

    def __init__(self, world, settings: LiveSettings):
        self.world = world
        self.s = settings
        self.server = None
        self.port: int | None = None
        self._period_s = 1.0 / settings.rate_hz
        self._next_s = 0.0
        self._next_slow_s = 0.0
        self._next_scalar_s = 0.0
        self._next_static_s = 0.0
        self._trail_dt_s = 1.0 / SLOW_HZ
        self._sub = None
        self.counters = {"publications": 0, "states": 0, "bad_states": 0}
        self.last_state_error = ""
        self._altitude_m = DEFAULT_ALTITUDE_M
        self._target_trail: deque = deque(maxlen=max(2, round(settings.trail_s * 2 * SLOW_HZ)))
        self._circle_z_m = math.nan
        self._circle_prim = None

    # ----- setup --------------------------------------------------------------------------
    def start(self) -> LiveView:
        import foxglove as fg
        from foxglove import messages as m
        from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

        self._m = m
        ctx = self._ctx = fg.Context()
        trail_len = max(2, round(self.s.trail_s * SLOW_HZ))
        self.tracks = [
            _Track(wv, _COLOURS[i % len(_COLOURS)], trail_len, fg, ctx)
            for i, wv in enumerate(self.world.vehicles)
        ]
        self.by_sysid = {t.sysid: t for t in self.tracks}
        self.tf = FrameTransformsChannel("/tf", context=ctx)
        self.scene_static = SceneUpdateChannel("/scene/static", context=ctx)
        self.scene_refs = SceneUpdateChannel("/scene/references", context=ctx)
        self.scene_trails = SceneUpdateChannel("/scene/trails", context=ctx)
        self.fleet = fg.Channel("/fleet/metrics", schema=FLEET_METRICS_SCHEMA, context=ctx)
        self._channels = [self.tf, self.scene_static, self.scene_refs, self.scene_trails, self.fleet]
        self._channels += [t.metrics for t in self.tracks]
        self._build_static_primitives()
        try:
            self.server = fg.start_server(name="flightd-sim", host=self.s.host, port=self.s.port, context=ctx)
        except Exception as e:  # the sdk raises its own error type for a taken port
            raise RuntimeError(f"live view: cannot listen on {self.s.host}:{self.s.port}: {e}") from e
        self.port = int(self.server.port)
        bus = getattr(self.world, "bus", None)
        if bus is not None:
            import zenoh

            # samples wait in Zenoh's own queue (no Python on Zenoh's threads); the loop thread
            # drains it when it draws, keeping the newest per vehicle. Keep the subscriber
            # object: dropping it undeclares the subscription.
            self._sub = bus.session.declare_subscriber(
                wire.state_key_expr(self.s.state_prefix), zenoh.handlers.RingChannel(STATE_QUEUE)
            )
        return self

    @property
    def url(self) -> str:
        return f"ws://{self.s.host}:{self.port}"

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # session already closed
                pass
            self._sub = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def _take_states(self) -> None:
        """Decode the newest queued state of every vehicle (loop thread)."""
        if self._sub is None:
            return
        newest: dict[int, bytes] = {}
        while (sample := self._sub.try_recv()) is not None:
            try:
                vid = wire.vehicle_id_from_key(str(sample.key_expr), self.s.state_prefix)
            except DecodeError:
                self.counters["bad_states"] += 1
                continue
            newest[vid] = sample.payload
        now = time.monotonic()
        for vid, payload in newest.items():
            tr = self.by_sysid.get(vid)
            if tr is None:
                continue
            try:
                tr.state = wire.decode_state(bytes(payload.to_bytes()))
                tr.state_recv_s = now
                self.counters["states"] += 1
            except DecodeError as e:
                self.counters["bad_states"] += 1
                self.last_state_error = str(e)

    # ----- per tick (loop thread) -----------------------------------------------------------
    def tick(self) -> None:
        """Publish what is due at the world's current time; cheap when nothing is."""
        t = self.world.t_s
        if t + 1e-9 < self._next_s or self.server is None:
            return
        if self.world.output_due(0):
            return  # the next tick sends a mocap frame at its deadline: publish after it
        self._next_s = t + self._period_s
        self.publish(t)

    def publish(self, t_s: float) -> None:
        """Publish the world at sim time ``t_s``: the transforms, and each slower group when due."""
        m = self._m
        w = self.world
        slow = t_s + 1e-9 >= self._next_slow_s
        if slow:  # trails are sampled whether or not anyone watches: a client sees the past
            self._next_slow_s = t_s + self._trail_dt_s
            for tr in self.tracks:
                p = tr.wv.vehicle.state.p_m
                tr.trail.append(m.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])))
            if getattr(w.target, "points_m", None) is None:
                tp, _v, _yaw = w.target.pose_at(t_s)
                self._target_trail.append(m.Point3(x=float(tp[0]), y=float(tp[1]), z=float(tp[2])))
        scalars = t_s + 1e-9 >= self._next_scalar_s
        if scalars:
            self._next_scalar_s = t_s + 1.0 / SCALAR_HZ
        static = t_s + 1e-9 >= self._next_static_s
        if static:
            self._next_static_s = t_s + 1.0 / STATIC_HZ
        if not any(c.has_sinks() for c in self._channels):
            return
        self.counters["publications"] += 1
        stamp_s = w.epoch_s + t_s
        ts = m.Timestamp.from_epoch_secs(stamp_s)
        log_ns = int(stamp_s * 1e9)
        tgt_p, tgt_q = w.target_pose(t_s)
        tgt_p = tuple(tgt_p.tolist())
        # plain tuples: numpy's per-call overhead dominates on 3-vectors
        poses = [
            (tr, tuple(tr.wv.vehicle.state.p_m.tolist()), tuple(tr.wv.vehicle.state.q.tolist()))
            for tr in self.tracks
        ]
        if self.tf.has_sinks():
            tfs = []
            for tr, p, q in poses:
                tfs.append(self._tf(m, ts, tr.frame, p, q))
                tfs.append(self._tf(m, ts, tr.level_frame, p, None))
            tfs.append(self._tf(m, ts, "target", tgt_p, tuple(tgt_q.tolist())))
            self.tf.log(m.FrameTransforms(transforms=tfs), log_time=log_ns)
        if scalars:
            self._take_states()
            now = time.monotonic()
            fresh = {
                tr.sysid: tr.state
                for tr in self.tracks
                if tr.state is not None and now - tr.state_recv_s < REFERENCE_STALE_S
            }
            refs = {
                vid: tuple(st.reference_m.tolist()) for vid, st in fresh.items() if st.reference_m is not None
            }
            if refs:
                self._altitude_m = sum(r[2] for r in refs.values()) / len(refs)
            steps = {vid: tuple(st.step_m.tolist()) for vid, st in fresh.items() if st.step_m is not None}
            self._publish_references(m, ts, log_ns, poses, refs, steps)
            self._publish_scalars(t_s, log_ns, poses, fresh, refs, tgt_p)
        if slow:
            self._publish_trails(m, ts, log_ns)
        if static:
            self._publish_static(m, ts, log_ns, tgt_p)

    def _publish_references(self, m, ts, log_ns: int, poses, refs, steps) -> None:
        """p_d as a sphere and a line from the vehicle to it, and h* as an arrow from p_d (from
        the vehicle while no reference is heard), in ``world``. ``refs``: id -> (3,) ENU;
        ``steps``: id -> (2,) ENU h*."""
        if not self.scene_refs.has_sinks():
            return
        ents = []
        for tr, p, _q in poses:
            r = refs.get(tr.sysid)
            h = steps.get(tr.sysid)
            if h is not None:
                arrow = self._step_arrow(m, ts, tr, p if r is None else r, h)
                if arrow is not None:
                    ents.append(arrow)
            if r is None:
                continue  # the last one drawn expires with its lifetime
            c = self._colour(m, tr.colour, 0.9)
            ents.append(
                self._entity(
                    m,
                    ts,
                    "world",
                    f"{tr.frame}/reference",
                    lifetime_s=REFERENCE_STALE_S,
                    spheres=[
                        m.SpherePrimitive(
                            pose=self._pose(m, r), size=self._v3(m, (0.12, 0.12, 0.12)), color=c
                        )
                    ],
                    lines=[
                        m.LinePrimitive(
                            type=m.LinePrimitiveLineType.LineStrip,
                            thickness=0.015,
                            points=[self._p3(m, p), self._p3(m, r)],
                            color=c,
                        )
                    ],
                )
            )
        if ents:
            self.scene_refs.log(m.SceneUpdate(entities=ents), log_time=log_ns)

    def _step_arrow(self, m, ts, tr: _Track, origin, h):
        """``uavN/step``: h* (2,) ENU as a horizontal arrow of length |h*| starting at ``origin``
        (3,) ENU; None when h* is too short to have a direction."""
        length = math.hypot(h[0], h[1])
        if length < STEP_MIN_M:
            return None
        half = 0.5 * math.atan2(h[1], h[0])  # the arrow points along its +x: a yaw about z
        head = min(STEP_HEAD_M, STEP_HEAD_FRACTION * length)
        return self._entity(
            m,
            ts,
            "world",
            f"{tr.frame}/step",
            lifetime_s=REFERENCE_STALE_S,
            arrows=[
                m.ArrowPrimitive(
                    pose=self._pose(m, origin, (math.cos(half), 0.0, 0.0, math.sin(half))),
                    shaft_length=length - head,
                    shaft_diameter=0.3 * min(0.05, head),
                    head_length=head,
                    head_diameter=0.8 * head,
                    color=self._colour(m, tr.colour, 1.0),
                )
            ],
        )

    def _publish_scalars(self, t_s: float, log_ns: int, poses, fresh, refs, tgt_p) -> None:
        bearings = np.array([math.atan2(p[1] - tgt_p[1], p[0] - tgt_p[0]) for _, p, _ in poses])
        spacing = spacing_errors_deg(bearings).tolist()
        for k, (tr, p, q) in enumerate(poses):
            if not tr.metrics.has_sinks():
                continue
            v = tr.wv.vehicle
            ap = tr.wv.autopilot
            dist = math.hypot(p[0] - tgt_p[0], p[1] - tgt_p[1])
            st = fresh.get(tr.sysid)
            vx, vy, vz = v.state.v_m_s.tolist()
            _w, x, y, _z = q
            msg = {
                "t_s": round(t_s, 4),
                "distance_to_target_m": dist,
                "target_distance_error_m": dist - self.s.target_distance_m,
                "spacing_error_deg": spacing[k],
                "heading_error_deg": heading_error_deg(p, q, tgt_p),
                "thrust_norm": v.thrust_n / v.af.max_thrust_n,
                # angle between body z and world z: its cosine is R[2][2]
                "tilt_deg": math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))),
                "altitude_m": p[2],
                "speed_m_s": math.sqrt(vx * vx + vy * vy + vz * vz),
                "autopilot_mode": ap.mode,
                "armed": bool(ap.armed),
                "mission_state": st.mission_state if st is not None else "",
            }
            if tr.sysid in refs:
                msg["reference_error_m"] = math.dist(p, refs[tr.sysid])
            tr.metrics.log(msg, log_time=log_ns)
        if self.fleet.has_sinks():
            sep = math.inf
            for i in range(len(poses)):
                for j in range(i + 1, len(poses)):
                    sep = min(sep, math.dist(poses[i][1], poses[j][1]))
            fleet = {
                "t_s": round(t_s, 4),
                "vehicles": len(poses),
                "spacing_error_max_deg": max((abs(e) for e in spacing), default=0.0),
                "states_heard": len(fresh),
            }
            if math.isfinite(sep):
                fleet["min_separation_m"] = sep
            self.fleet.log(fleet, log_time=log_ns)

    def _publish_trails(self, m, ts, log_ns: int) -> None:
        if not self.scene_trails.has_sinks():
            return
        ents = []
        for tr in self.tracks:
            if len(tr.trail) >= 2:
                ents.append(self._line_entity(m, ts, f"{tr.frame}/trail", list(tr.trail), tr.colour, 0.8))
        if len(self._target_trail) >= 2:  # a random walk: its last minute
            ents.append(
                self._line_entity(m, ts, "target/path", list(self._target_trail), (0.3, 0.3, 0.3), 0.9)
            )
        if ents:
            self.scene_trails.log(m.SceneUpdate(entities=ents), log_time=log_ns)

    def _line_entity(self, m, ts, ident: str, points: list, rgb, alpha: float):
        return self._entity(
            m,
            ts,
            "world",
            ident,
            lines=[
                m.LinePrimitive(
                    type=m.LinePrimitiveLineType.LineStrip,
                    thickness=0.02,
                    points=points,
                    color=self._colour(m, rgb, alpha),
                )
            ],
        )

    def _build_static_primitives(self) -> None:
        """The primitives of the frame-locked entities, built once (re-sent at STATIC_HZ)."""
        m = self._m
        a = ARM_LENGTH_M * math.sqrt(0.5)
        rotors = [(a, a), (-a, -a), (a, -a), (-a, a)]
        d = self.s.safety_distance_m
        for tr in self.tracks:
            c = self._colour(m, tr.colour, 1.0)
            tr.body_prims = {
                "lines": [
                    m.LinePrimitive(
                        type=m.LinePrimitiveLineType.LineList,
                        thickness=0.025,
                        points=[m.Point3(x=x, y=y, z=0.0) for x, y in rotors],
                        color=c,
                    )
                ],
                "cylinders": [
                    m.CylinderPrimitive(
                        pose=self._pose(m, (x, y, 0.01)),
                        size=self._v3(m, (0.12, 0.12, 0.01)),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=self._colour(m, tr.colour, 0.5),
                    )
                    for x, y in rotors
                ],
                "arrows": [
                    m.ArrowPrimitive(
                        pose=self._pose(m, (0.0, 0.0, 0.0)),
                        shaft_length=0.22,
                        shaft_diameter=0.02,
                        head_length=0.08,
                        head_diameter=0.06,
                        color=self._colour(m, (0.9, 0.1, 0.1), 1.0),
                    )
                ],
                "texts": [
                    m.TextPrimitive(
                        pose=self._pose(m, (0.0, 0.0, 0.2)),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=c,
                        text=tr.frame,
                    )
                ],
            }
            # horizontal because its frame is the vehicle's position without its attitude
            tr.safety_prims = {
                "cylinders": [
                    m.CylinderPrimitive(
                        pose=self._pose(m, (0.0, 0.0, 0.0)),
                        size=self._v3(m, (d, d, 0.01)),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=self._colour(m, tr.colour, 0.18),
                    )
                ]
            }
        self._target_prims = {
            "cubes": [
                m.CubePrimitive(
                    pose=self._pose(m, (0.0, 0.0, 0.1)),
                    size=self._v3(m, (0.4, 0.25, 0.2)),
                    color=self._colour(m, (0.2, 0.2, 0.2), 0.9),
                )
            ],
            "arrows": [
                m.ArrowPrimitive(
                    pose=self._pose(m, (0.2, 0.0, 0.1)),
                    shaft_length=0.15,
                    shaft_diameter=0.03,
                    head_length=0.08,
                    head_diameter=0.07,
                    color=self._colour(m, (0.9, 0.1, 0.1), 1.0),
                )
            ],
        }
        pts = getattr(self.world.target, "points_m", None)
        self._route_prim = None
        if pts is not None and len(pts) >= 2:  # a waypoint path: the whole route (closed when it loops)
            self._route_prim = m.LinePrimitive(
                type=m.LinePrimitiveLineType.LineStrip,
                thickness=0.02,
                points=[m.Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in pts],
                color=self._colour(m, (0.3, 0.3, 0.3), 0.9),
            )

    def _circle(self, m, z_m: float):
        """The formation circle at height ``z_m`` in the target's frame (rebuilt when it moves)."""
        if self._circle_prim is None or abs(z_m - self._circle_z_m) > CIRCLE_REBUILD_M:
            self._circle_z_m = z_m
            self._circle_prim = m.LinePrimitive(
                type=m.LinePrimitiveLineType.LineLoop,
                thickness=0.02,
                points=[
                    m.Point3(x=float(a), y=float(b), z=z_m) for a, b in circle_xy(self.s.target_distance_m)
                ],
                color=self._colour(m, (0.0, 0.6, 0.6), 0.8),
            )
        return self._circle_prim

    def _publish_static(self, m, ts, log_ns: int, tgt_p) -> None:
        """Everything that moves only with a frame, re-sent so that a client that joins late gets it."""
        if not self.scene_static.has_sinks():
            return
        ents = []
        for tr in self.tracks:
            ents.append(self._entity(m, ts, tr.frame, f"{tr.frame}/body", frame_locked=True, **tr.body_prims))
            ents.append(
                self._entity(
                    m, ts, tr.level_frame, f"{tr.frame}/safety", frame_locked=True, **tr.safety_prims
                )
            )
        ents.append(self._entity(m, ts, "target", "target/body", frame_locked=True, **self._target_prims))
        # locked to the target's frame: the circle rides with the target between updates
        ents.append(
            self._entity(
                m,
                ts,
                "target",
                "formation/circle",
                frame_locked=True,
                lines=[self._circle(m, self._altitude_m - float(tgt_p[2]))],
            )
        )
        if self._route_prim is not None:
            ents.append(self._entity(m, ts, "world", "target/path", lines=[self._route_prim]))
        self.scene_static.log(m.SceneUpdate(entities=ents), log_time=log_ns)

    # ----- message helpers --------------------------------------------------------------------
    @staticmethod
    def _v3(m, v):
        return m.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    @staticmethod
    def _p3(m, v):
        return m.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    @staticmethod
    def _pose(m, p, q=None):
        rot = m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        if q is not None:
            rot = m.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))
        return m.Pose(position=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=rot)

    @staticmethod
    def _colour(m, rgb, a: float):
        return m.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)

    @staticmethod
    def _tf(m, ts, child: str, p, q):
        """``world`` -> ``child`` at ``p`` (ENU), attitude ``q`` ``[w, x, y, z]`` (None: level)."""
        rot = m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        if q is not None:
            rot = m.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))
        return m.FrameTransform(
            timestamp=ts,
            parent_frame_id="world",
            child_frame_id=child,
            translation=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            rotation=rot,
        )

    @staticmethod
    def _entity(
        m, ts, frame: str, ident: str, *, lifetime_s: float = 0.0, frame_locked: bool = False, **prims
    ):
        life = None
        if lifetime_s > 0:
            sec = int(lifetime_s)
            life = m.Duration(sec=sec, nsec=round((lifetime_s - sec) * 1e9))
        return m.SceneEntity(
            timestamp=ts, frame_id=frame, id=ident, lifetime=life, frame_locked=frame_locked, **prims
        )


def start_live(settings: LiveSettings | None, world) -> LiveView | None:
    """Start the live view for ``world`` (None when ``settings`` is None)."""
    if settings is None:
        return None
    return LiveView(world, settings).start()
