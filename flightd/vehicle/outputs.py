"""What goes out besides setpoints: the published vehicle state and the flight log.

The flight log also carries Foxglove's well-known types (``/tf``, ``/reference``, ``/scene``;
see :mod:`flightd.io.foxglove_schemas` and ``docs/flight-log-foxglove.md``), decimated to
:data:`FOXGLOVE_POSE_HZ` and :data:`FOXGLOVE_SCENE_HZ`; their cost is in
``benchmarks/RESULTS.md``.

Threads: :class:`StatePublisher` runs on the event loop (``state.publish_rate_hz``). The
:class:`FlightRecorder` is written from every thread (one record per call: the flight log
encodes and enqueues it, and only its own writer thread touches the file, so a full or blocked
disk drops records, counted in the state's ``drops`` and the ``/timing`` record, and never
stalls a caller); the control thread only appends each setpoint it sent, as it is, to the flight
log's queue (:meth:`FlightRecorder.record_setpoint`), and the flight log's writer thread
encodes it (:func:`encode_setpoint`), so neither the tick nor the event loop encodes them. The
state publisher's records (``/state``, ``/timing``, ``/tf``, ``/reference``, ``/scene``) are
built on the event loop and encoded in the writer's batches too
(:meth:`FlightRecorder.log_record`, :func:`encode_frame_transform`,
:func:`encode_pose_in_frame`). Opening, rotating and closing run on the event loop.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from flightd.compiled import optional_extension
from flightd.io import foxglove_schemas as fx
from flightd.io import wire
from flightd.vehicle import mission as ms
from flightd.vehicle.state import formation_slot

# the compiled twins of the record encoders below (optional; the interface
# flightd.io.flightlog.FLIGHTLOG_C_API names, not imported here: the flight log loads late)
_flightlog_c = optional_extension("flightd.io._flightlog_c", 1)

log = logging.getLogger("flightd.daemon")

#: one ``/state`` record per this many published states
STATE_RECORD_EVERY = 5
#: about this rate (Hz) of ``/tf`` and ``/reference`` records (smooth enough to replay in 3D)
FOXGLOVE_POSE_HZ = 10.0
#: about this rate (Hz) of ``/scene`` records (the target and the peers as this vehicle saw them)
FOXGLOVE_SCENE_HZ = 2.0

_TARGET_RGBA = (1.0, 0.55, 0.0, 0.9)
_PEER_RGBA = {"active": (0.2, 0.8, 0.2, 0.9), "avoided": (0.9, 0.1, 0.1, 0.9), "stale": (0.6, 0.6, 0.6, 0.6)}
_LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)


def setpoint_record(sp, phase: str) -> dict:
    """The ``/setpoint`` record of setpoint ``sp`` (:class:`~flightd.vehicle.control_step.Setpoint`)
    sent in control phase ``phase``."""
    return {
        "roll_deg": sp.roll_deg,
        "pitch_deg": sp.pitch_deg,
        "yaw_deg": sp.yaw_deg,
        "thrust_norm": sp.thrust_norm,
        "reference_m": list(sp.reference_m),
        "velocity_ref_m_s": list(sp.velocity_ref_m_s),
        "yaw_ref_rad": sp.yaw_ref_rad,
        "force_n": list(sp.force_n),
        "hover_thrust_norm": sp.hover_thrust_norm,
        "hover_test_ratio": sp.hover_test_ratio,
        "phase": phase,
        "note": sp.note,
    }


_SETPOINT_JSON = (
    '{"roll_deg":%s,"pitch_deg":%s,"yaw_deg":%s,"thrust_norm":%s,"reference_m":[%s,%s,%s],'
    '"velocity_ref_m_s":[%s,%s,%s],"yaw_ref_rad":%s,"force_n":[%s,%s,%s],"hover_thrust_norm":%s,'
    '"hover_test_ratio":%s,"phase":%s,"note":%s}'
)
_float_repr = float.__repr__
_json_str = json.encoder.encode_basestring_ascii
_JUST_FLOAT = {float}


def encode_setpoint(values: tuple) -> bytes:
    """The JSON bytes of the ``/setpoint`` record of ``values = (sp, phase)``, byte for byte
    what :func:`flightd.io.flightlog.encode_json` makes of :func:`setpoint_record` (the flight
    log's writer thread). Plain finite floats and strings are formatted directly (``json``
    writes a float as its ``repr`` and a string ASCII-escaped); anything else (an integer, a
    numpy scalar, a non-finite value) takes ``encode_json``'s own path."""
    sp, phase = values
    floats = (
        sp.roll_deg,
        sp.pitch_deg,
        sp.yaw_deg,
        sp.thrust_norm,
        *sp.reference_m,
        *sp.velocity_ref_m_s,
        sp.yaw_ref_rad,
        *sp.force_n,
        sp.hover_thrust_norm,
        sp.hover_test_ratio,
    )
    note = sp.note
    if (
        len(floats) == 16
        and len(sp.reference_m) == len(sp.velocity_ref_m_s) == len(sp.force_n) == 3
        and {*map(type, floats)} == _JUST_FLOAT
        and math.isfinite(sum(floats))
        and type(phase) is str
        and type(note) is str
    ):
        return (_SETPOINT_JSON % (*map(_float_repr, floats), _json_str(phase), _json_str(note))).encode()
    from flightd.io.flightlog import encode_json

    return encode_json(setpoint_record(sp, phase))


#: the fields of a ``/planner`` record, in their order (:func:`planner_record`)
PLANNER_FIELDS = (
    "p_d_m",
    "v_d_m_s",
    "yaw_rad",
    "cost",
    "n",
    "peers",
    "avoided",
    "plan_s",
    "own_m",
    "own_from",
    "own_v_m_s",
)


def planner_record(values: tuple) -> dict:
    """The ``/planner`` record of one planning step, ``values`` in the order of
    :data:`PLANNER_FIELDS` (see :meth:`flightd.vehicle.planner_loop.PlannerLoop.plan_once`)."""
    return dict(zip(PLANNER_FIELDS, values, strict=True))


_PLANNER_JSON = (
    '{"p_d_m":[%s,%s,%s],"v_d_m_s":[%s,%s,%s],"yaw_rad":%s,"cost":%s,"n":%s,"peers":[%s],'
    '"avoided":[%s],"plan_s":%s,"own_m":[%s,%s,%s],"own_from":%s,"own_v_m_s":%s}'
)
_int_repr = int.__repr__


def _plain_ints(v) -> bool:
    return type(v) is list and all(type(x) is int for x in v)


def encode_planner(values: tuple) -> bytes:
    """The JSON bytes of :func:`planner_record` ``(values)``, byte for byte what
    :func:`flightd.io.flightlog.encode_json` makes of it (the flight log's writer thread).
    Plain finite floats, integers and strings are formatted directly; anything else (a numpy
    value, a non-finite number, another shape) takes ``encode_json``'s own path."""
    p_d, v_d, yaw, cost, n, peers, avoided, plan_s, own, own_from, own_v = values
    if (
        type(p_d) is list
        and type(v_d) is list
        and type(own) is list
        and len(p_d) == len(v_d) == len(own) == 3
        and (own_v is None or (type(own_v) is list and len(own_v) == 3))
        and type(n) is int
        and type(own_from) is str
        and _plain_ints(peers)
        and _plain_ints(avoided)
    ):
        floats = [*p_d, *v_d, yaw, cost, plan_s, *own]
        if own_v is not None:
            floats += own_v
        if {*map(type, floats)} == _JUST_FLOAT and math.isfinite(sum(floats)):
            r = _float_repr
            return (
                _PLANNER_JSON
                % (
                    r(p_d[0]),
                    r(p_d[1]),
                    r(p_d[2]),
                    r(v_d[0]),
                    r(v_d[1]),
                    r(v_d[2]),
                    r(yaw),
                    r(cost),
                    _int_repr(n),
                    ",".join(map(_int_repr, peers)),
                    ",".join(map(_int_repr, avoided)),
                    r(plan_s),
                    r(own[0]),
                    r(own[1]),
                    r(own[2]),
                    _json_str(own_from),
                    "null" if own_v is None else f"[{r(own_v[0])},{r(own_v[1])},{r(own_v[2])}]",
                )
            ).encode()
    from flightd.io.flightlog import encode_json

    return encode_json(planner_record(values))


def _encode_json(rec) -> bytes:
    """:func:`flightd.io.flightlog.encode_json` of ``rec`` (imported where first needed, on the
    flight log's writer thread)."""
    from flightd.io.flightlog import encode_json

    return encode_json(rec)


def _same(rec):
    return rec


_TF_JSON = (
    '{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":%s,"child_frame_id":%s,'
    '"translation":{"x":%s,"y":%s,"z":%s},"rotation":{"x":%s,"y":%s,"z":%s,"w":%s}}'
)
_POSE_JSON = (
    '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":%s,'
    '"pose":{"position":{"x":%s,"y":%s,"z":%s},"orientation":{"x":%s,"y":%s,"z":%s,"w":%s}}}'
)


def _pose_floats(t_ns, frame_ids: tuple, position_m, q_wxyz) -> tuple | None:
    """``(sec, nsec, *frame ids as JSON, *position, x, y, z, w as JSON)`` when every value is of
    the usual plain kind (an int time >= 0, ``str`` frames, 3 + 4 finite floats), else None."""
    if type(t_ns) is not int or t_ns < 0 or len(position_m) != 3 or len(q_wxyz) != 4:
        return None
    for f in frame_ids:
        if type(f) is not str:
            return None
    floats = (*position_m, q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0])
    if {*map(type, floats)} != _JUST_FLOAT or not math.isfinite(sum(floats)):
        return None
    return (*divmod(t_ns, 1_000_000_000), *map(_json_str, frame_ids), *map(_float_repr, floats))


def encode_frame_transform(values: tuple) -> bytes:
    """The JSON bytes of ``foxglove_schemas.frame_transform(*values)``, ``values = (t_ns, parent,
    child, position_m, q_wxyz)``, byte for byte what :func:`flightd.io.flightlog.encode_json`
    makes of it (the flight log's writer thread). Plain finite floats, an int time and ``str``
    frames are formatted directly; anything else takes ``encode_json``'s own path."""
    t_ns, parent, child, position_m, q_wxyz = values
    parts = _pose_floats(t_ns, (parent, child), position_m, q_wxyz)
    if parts is None:
        return _encode_json(fx.frame_transform(*values))
    return (_TF_JSON % parts).encode()


def encode_pose_in_frame(values: tuple) -> bytes:
    """The JSON bytes of ``foxglove_schemas.pose_in_frame(*values)``, ``values = (t_ns,
    frame_id, position_m, q_wxyz)``, byte for byte what :func:`flightd.io.flightlog.encode_json`
    makes of it (the flight log's writer thread), formatted directly as
    :func:`encode_frame_transform` is."""
    t_ns, frame_id, position_m, q_wxyz = values
    parts = _pose_floats(t_ns, (frame_id,), position_m, q_wxyz)
    if parts is None:
        return _encode_json(fx.pose_in_frame(*values))
    return (_POSE_JSON % parts).encode()


if _flightlog_c is not None:
    # the flight log's compiled packing encodes these records itself (the same bytes; what it
    # leaves, these functions encode)
    _flightlog_c.ENCODERS.update(
        {
            encode_setpoint: _flightlog_c.encode_setpoint,
            encode_planner: _flightlog_c.encode_planner,
            encode_frame_transform: _flightlog_c.encode_frame_transform,
            encode_pose_in_frame: _flightlog_c.encode_pose_in_frame,
        }
    )


def seen_scene(
    t_ns: int, target_m, target_lost: bool, peers: dict, active: dict, avoided: dict, lifetime_s: float
) -> dict:
    """foxglove.SceneUpdate (frame ``world``) of the target and the peers as one vehicle sees
    them: ``target_m`` (3,) ENU or None; ``peers`` id → :class:`flightd.vehicle.state.PeerInfo`;
    ``active`` / ``avoided`` id → position (the peer table's verdicts). Entities expire after
    ``lifetime_s`` unless renewed, so a target or peer no longer heard disappears."""
    ents = []
    if target_m is not None:
        label = "target (lost)" if target_lost else "target"
        ents.append(
            fx.entity(
                t_ns,
                fx.WORLD_FRAME,
                "target",
                lifetime_s=lifetime_s,
                cylinders=[fx.cylinder(target_m, 0.4, 0.1, _TARGET_RGBA)],
                texts=[fx.text((target_m[0], target_m[1], target_m[2] + 0.3), label, _LABEL_RGBA)],
            )
        )
    for vid, info in peers.items():
        p = info.position_m
        if p is None:
            continue
        verdict = "active" if vid in active else "avoided" if vid in avoided else "stale"
        ents.append(
            fx.entity(
                t_ns,
                fx.WORLD_FRAME,
                f"peer{vid}",
                lifetime_s=lifetime_s,
                spheres=[fx.sphere(p, 0.3, _PEER_RGBA[verdict])],
                texts=[
                    fx.text(
                        (p[0], p[1], p[2] + 0.3),
                        f"{fx.vehicle_frame(vid)} {info.mission_state} ({verdict})",
                        _LABEL_RGBA,
                    )
                ],
            )
        )
    return fx.scene_update(ents)


class FlightRecorder:
    """The flight log of one vehicle: one MCAP file per flight (a new one at each arming; 00
    covers start-up on the ground) in ``log_dir``, or nothing when ``flight_log`` is off.
    ``factory(path)``: the writer (default :class:`flightd.io.flightlog.FlightLog`). An error of
    the writer disables it and the vehicle flies on without one."""

    def __init__(self, cfg, factory=None):
        self.vid = cfg.vehicle_id
        self.enabled = bool(cfg.flight_log)
        self.log_dir = cfg.log_dir
        self._factory = factory
        self._log = None
        self._flight_no = 0
        #: every file opened so far (its counters add up to the run's), and records offered while
        #: the log was on but no file could be opened
        self._files: list = []
        self._unavailable = 0
        self._open_failed = False
        self._decimate: dict[str, int] = {}
        #: handed to each file's writer (:attr:`flightd.io.flightlog.FlightLog.wake_slot`)
        self.wake_slot: Callable[[float], float] | None = None

    @property
    def writing(self) -> bool:
        """A flight log is open."""
        return self._log is not None

    # -- records (any thread) -----------------------------------------------------------------

    def log(self, topic: str, rec: dict) -> None:
        """One record on ``topic``, stamped now (wall clock, ns)."""
        self.log_at(topic, time.time_ns(), rec)

    def log_at(self, topic: str, t_ns: int, rec: dict) -> None:
        fl = self._log
        if fl is None:
            if self._open_failed:
                self._unavailable += 1
        else:
            try:
                if fl.log(topic, t_ns, rec) is False:
                    # refused: by a file that rotate() (event loop) replaced and closed since this
                    # thread took it, the record goes to the new one, as record_setpoint does
                    cur = self._log
                    if cur is not None and cur is not fl:
                        cur.log(topic, t_ns, rec)
            except Exception as exc:  # the flight log must never take the vehicle down
                self._log = None
                log.error("flight log disabled after an error: %s", exc)

    def log_every(self, topic: str, every: int, rec: dict, key: str = "") -> None:
        """One record in ``every`` per ``key`` (default: the topic): high-rate inputs are
        downsampled in the flight log."""
        k = key or topic
        n = self._decimate.get(k, 0)
        self._decimate[k] = n + 1
        if n % every == 0:
            self.log(topic, rec)

    def log_values(
        self, topic: str, encode: Callable[[tuple], bytes], values: tuple, record, t_ns: int | None = None
    ) -> None:
        """One record on ``topic``, stamped ``t_ns`` (default: now), that the flight log's writer
        thread encodes (``encode(values)`` → JSON bytes, the bytes
        :func:`flightd.io.flightlog.encode_json` makes of ``record(values)``, the record as a
        dict). ``values`` must not change after the call (any thread)."""
        fl = self._log
        if fl is None:
            if self._open_failed:
                self._unavailable += 1
            return
        if t_ns is None:
            t_ns = time.time_ns()
        if not hasattr(fl, "log_values"):  # a writer of another kind: encoded here
            self.log_at(topic, t_ns, record(values))
            return
        try:
            if not fl.log_values(topic, t_ns, encode, values):
                cur = self._log
                if cur is not None and cur is not fl:  # rotated meanwhile: see log_at
                    cur.log_values(topic, t_ns, encode, values)
        except Exception as exc:  # the flight log must never take the vehicle down
            self._log = None
            log.error("flight log disabled after an error: %s", exc)

    def log_record(self, topic: str, rec: dict, t_ns: int | None = None) -> None:
        """One record on ``topic``, stamped ``t_ns`` (default: now), that the flight log's writer
        thread encodes (:func:`flightd.io.flightlog.encode_json`): for the event loop's records,
        so that their encoding joins the writer's batch. ``rec`` must be built for this call
        and not be changed after it, nor anything in it (any thread)."""
        self.log_values(topic, _encode_json, rec, _same, t_ns)

    def record_setpoint(self, t_ns: int, sp, phase: str) -> None:
        """Record a sent setpoint (control thread): appended as it is to the flight log's queue,
        whose writer thread encodes it (:func:`encode_setpoint`)."""
        fl = self._log
        if fl is None:
            return
        if not hasattr(fl, "log_values"):  # a writer of another kind: encoded here
            self.log_at("/setpoint", t_ns, setpoint_record(sp, phase))
            return
        try:
            if not fl.log_values("/setpoint", t_ns, encode_setpoint, (sp, phase)):
                cur = self._log
                if cur is not None and cur is not fl:  # the file was rotated meanwhile
                    cur.log_values("/setpoint", t_ns, encode_setpoint, (sp, phase))
        except Exception as exc:  # the flight log must never take the vehicle down
            self._log = None
            log.error("flight log disabled after an error: %s", exc)

    def counters(self) -> dict[str, int]:
        """Flight-log records written and dropped over the whole run (every file of it; any
        thread): ``flight_log_written``, ``flight_log_dropped`` (a full or failing disk, a writer
        behind a slow disk, no file at all) and ``flight_log_encode_errors``."""
        written = dropped = encode = 0
        for fl in tuple(self._files):
            c = fl.counters() if hasattr(fl, "counters") else {}
            written += c.get("written", 0)
            dropped += c.get("dropped", 0)
            encode += c.get("encode_errors", 0)
        return {
            "flight_log_written": written,
            "flight_log_dropped": dropped + self._unavailable,
            "flight_log_encode_errors": encode,
        }

    def drops(self) -> dict[str, int]:
        """For the state message's ``drops``: ``{"flight_log": n}`` once records were dropped,
        ``n`` being :meth:`counters`' ``flight_log_dropped`` (any thread; read at every published
        state, so it reads each file's ``dropped`` count without building its counters)."""
        n = self._unavailable
        for fl in tuple(self._files):
            d = getattr(fl, "dropped", None)
            if type(d) is not int:
                d = fl.counters().get("dropped", 0) if hasattr(fl, "counters") else 0
            n += d
        return {"flight_log": n} if n else {}

    # -- files (event loop) -------------------------------------------------------------------

    def open(self) -> None:
        """Open the current flight's file (nothing when the flight log is off)."""
        if not self.enabled:
            return
        try:
            factory = self._factory
            if factory is None:
                from flightd.io.flightlog import FlightLog as factory
            os.makedirs(self.log_dir, exist_ok=True)
            name = time.strftime(f"flight-uav{self.vid}-%Y%m%dT%H%M%S", time.gmtime())
            name += f"-{self._flight_no:02d}.mcap"
            path = os.path.join(self.log_dir, name)
            self._log = factory(path)
            if self.wake_slot is not None and hasattr(self._log, "wake_slot"):
                self._log.wake_slot = self.wake_slot
            self._files.append(self._log)
            self._open_failed = False
            log.info("vehicle %d: flight log %s", self.vid, path)
        except Exception as exc:
            log.error("flight log not available (%s): flying without one", exc)
            self._log = None
            self._open_failed = True

    def rotate(self) -> None:
        """Start the next flight's file (event loop); the old one is closed in the loop's
        executor, so the loop does not wait for its flush."""
        if not self.enabled:
            return
        old = self._log
        self._flight_no += 1
        self.open()
        if old is not None:
            asyncio.get_running_loop().run_in_executor(None, old.close)

    def close(self, timing: dict) -> None:
        """Write the final ``/timing`` record and close (at exit)."""
        if self._log is None:
            return
        self.log("/timing", timing)
        fl, self._log = self._log, None
        try:
            fl.close()
        except Exception as exc:
            log.error("closing the flight log: %s", exc)


def _frame_transform(values: tuple) -> dict:
    return fx.frame_transform(*values)


def _pose_in_frame(values: tuple) -> dict:
    return fx.pose_in_frame(*values)


_ZERO3 = (0.0, 0.0, 0.0)
_Q_IDENTITY = (1.0, 0.0, 0.0, 0.0)


class StateValues(NamedTuple):
    """The published state as plain values: the fields of :class:`flightd.io.wire.VehicleState`
    in its order (positions and the quaternion as float tuples, the peer ids sorted), for
    :func:`flightd.io.wire.encode_state_values`."""

    vehicle_id: int
    stamp_s: float
    mission_state: str
    position_m: tuple[float, ...]
    velocity_m_s: tuple[float, ...]
    q: tuple[float, ...]
    reference_m: tuple[float, ...] | None
    yaw_ref_rad: float | None
    flight_mode: str
    armed: bool
    in_air: bool
    healthy: bool
    last_error: str
    drops: dict[str, int]
    formation_slot: int | None
    target_lost: bool
    peers_active: tuple[int, ...]
    peers_avoided: tuple[int, ...]
    step_m: tuple[float, ...] | list[float] | None


class Status(NamedTuple):
    """What the daemon itself knows for the state message."""

    mission_state: str
    last_error: str
    telemetry: object  # flightd.io.autopilot.Telemetry
    connected: bool


class StatePublisher:
    """The ``flightd/<id>/state`` stream, the ``/state`` and ``/timing`` records, and the
    flight-log drain, at ``state.publish_rate_hz`` on the event loop.

    Reads (never writes) the other parts: ``control`` (the control loop: ``self_track``,
    ``last_setpoint``, ``plan``, ``step.plan_timeout_s``, ``target_lost``, ``timing_summary()``,
    ``mocap_summary()``), ``gate`` (``commanding``, ``tripped``), ``inputs`` (``drops``,
    ``peers``) and ``status()`` (a :class:`Status`).
    ``every_second``: callables run about once a second (housekeeping such as Zenoh's thread
    priorities); ``on_publish(stamp_s, payload)``: told the stamp and the encoded bytes of each
    state just before it goes out; ``take_peer_states()``: applies the queued peer states before
    each slot reads the peer table (default: ``inputs.take_peer_states``).
    """

    def __init__(
        self,
        cfg,
        recorder: FlightRecorder,
        *,
        control,
        gate,
        inputs,
        status: Callable[[], Status],
        every_second: tuple[Callable[[], None], ...] = (),
        on_publish: Callable[[float, bytes], None] | None = None,
        take_peer_states: Callable[[], None] | None = None,
    ):
        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.recorder = recorder
        self._control = control
        self._gate = gate
        self._inputs = inputs
        self._status = status
        self._every_second = every_second
        self._on_publish = on_publish
        self._take_peer_states = take_peer_states
        #: the publishing period, s (other periodic work of the same period may join it: add_job)
        self.period_s = 1.0 / cfg.state_publish_rate_hz
        self._jobs: list[Callable[[], bool]] = []
        rate_hz = cfg.state_publish_rate_hz
        self._per_second = max(1, int(rate_hz))
        self._pose_every = max(1, round(rate_hz / FOXGLOVE_POSE_HZ))
        self._scene_every = max(1, round(rate_hz / FOXGLOVE_SCENE_HZ))
        #: slots so far
        self._n = 0
        self._frame = fx.vehicle_frame(self.vid)
        log.info(
            "vehicle %d: state encoder %s", self.vid, "compiled" if wire.STATE_ENCODER == "c" else "Python"
        )

    def add_job(self, job: Callable[[], bool]) -> None:
        """Run ``job()`` on the event loop in every publishing slot from the next one on, after
        the peer states are taken and before the state is read (so the state shows what the
        job did); it is dropped once it returns False. A job handles its own errors: one that
        raises is logged and dropped. Periodic work of the publishing period joins this slot
        instead of waking the loop on its own (the mission supervisor's steps)."""
        self._jobs.append(job)

    def _run_jobs(self) -> None:
        for job in tuple(self._jobs):
            try:
                keep = job()
            except Exception:
                log.exception("periodic job %r failed: dropped", job)
                keep = False
            if not keep:
                self._jobs.remove(job)

    def state_values(self, now: float) -> StateValues:
        """The vehicle's state at monotonic ``now``, as plain values (what :meth:`slot` sends)."""
        tr = self._control.self_track
        # One snapshot: the control thread replaces the track while this runs, and position,
        # velocity and attitude must come from the same sample.
        snap = tr.snapshot
        status = self._status()
        tel = status.telemetry
        hb = tel.heartbeat  # one read: the mode and the armed flag of the same heartbeat
        sp = self._control.last_setpoint if self._gate.commanding else None
        # One read of the plan: h* and its time stamp come from the same plan.
        plan = self._control.plan
        step = None
        if sp is not None and plan is not None and now - plan.t_s <= self._control.step.plan_timeout_s:
            step = plan.step_m
            if step is not None:
                step = step.tolist() if type(step) is np.ndarray else tuple(step)
        peers = self._inputs.peers
        active = peers.active(now)
        healthy = (
            tr.fresh(now, self.cfg.safety.mocap_timeout_s) and status.connected and not self._gate.tripped
        )
        if snap is None:
            p, q, v = _ZERO3, _Q_IDENTITY, _ZERO3
        else:
            p, q, v = snap
        mission_state = status.mission_state
        active_ids = tuple(sorted(active))
        drops = self._inputs.drops.snapshot()  # a copy: {**it, **log_drops} in one dict
        log_drops = self.recorder.drops()
        if log_drops:
            drops.update(log_drops)
        return StateValues(
            self.vid,
            time.time(),
            mission_state,
            p,
            v,
            q,
            None if sp is None else sp.reference_m,
            None if sp is None else sp.yaw_ref_rad,
            "" if hb is None else hb.flight_mode,
            hb is not None and hb.armed,
            bool(tel.in_air),
            bool(healthy),
            status.last_error,
            drops,
            formation_slot(self.vid, active_ids) if mission_state in ms.FLYING else None,
            bool(self._control.target_lost),
            active_ids,
            tuple(sorted(peers.avoided(now))),
            step,
        )

    def state_message(self, now: float) -> wire.VehicleState:
        """The vehicle's state at monotonic ``now`` (:meth:`state_values` as the wire's message)."""
        return wire.VehicleState(*self.state_values(now))

    def record_pose(self, msg: StateValues | wire.VehicleState) -> None:
        """``/tf`` (world → ``uav<id>``) and, while commanding, ``/reference`` of ``msg``."""
        if self._control.self_track.snapshot is None:
            return  # no pose yet: the state's placeholder is not a pose
        t_ns = time.time_ns()
        rec = self.recorder
        tf = (t_ns, fx.WORLD_FRAME, self._frame, msg.position_m, msg.q)
        rec.log_values("/tf", encode_frame_transform, tf, _frame_transform, t_ns)
        if msg.reference_m is not None:
            yaw = 0.0 if msg.yaw_ref_rad is None else msg.yaw_ref_rad
            ref = (t_ns, fx.WORLD_FRAME, msg.reference_m, fx.yaw_quat(yaw))
            rec.log_values("/reference", encode_pose_in_frame, ref, _pose_in_frame, t_ns)

    def record_scene(self, now: float, lifetime_s: float) -> None:
        """``/scene``: the target and the peers as this vehicle sees them at monotonic ``now``."""
        t_ns = time.time_ns()
        snap = self._control.target_track.snapshot
        peers = self._inputs.peers
        self.recorder.log_record(
            "/scene",
            seen_scene(
                t_ns,
                None if snap is None else snap[0],
                bool(self._control.target_lost),
                peers.peers,
                peers.active(now),
                peers.avoided(now),
                lifetime_s,
            ),
            t_ns,
        )

    def slot(self, publisher) -> None:
        """One publishing slot (event loop): the queued peer states taken, the jobs run, the
        state built, encoded and put on ``publisher`` (a Zenoh publisher on the state key),
        and the slot's flight-log records and housekeeping. Errors are logged, never raised."""
        self._n = n = self._n + 1
        t0 = time.monotonic()
        try:
            take = self._take_peer_states or getattr(self._inputs, "take_peer_states", None)
            if take is not None:
                take()  # the peer states that arrived since the last reader, before reading
        except Exception as exc:
            log.exception("taking peer states failed: %s", exc)
        if self._jobs:
            self._run_jobs()
        try:
            msg = self.state_values(t0)
            payload = wire.encode_state_values(*msg)
            if self._on_publish is not None:
                self._on_publish(msg.stamp_s, payload)  # before the put: its echo may come back at once
            publisher.put(payload)
            per_second = self._per_second
            if n % per_second == 1 % per_second:
                for hook in self._every_second:
                    hook()
            if n % STATE_RECORD_EVERY == 0:
                self.record_state(msg, t0)
            if n % per_second == 0:
                self.recorder.log_record(
                    "/timing", {**self._control.timing_summary(), **self.recorder.counters()}
                )
            if self.recorder.writing:
                if n % self._pose_every == 0:
                    self.record_pose(msg)
                if n % self._scene_every == 0:
                    self.record_scene(t0, 2.5 * self._scene_every / self.cfg.state_publish_rate_hz)
        except Exception as exc:
            log.exception("state publish failed: %s", exc)

    def record_state(self, msg: StateValues | wire.VehicleState, now: float) -> None:
        """The ``/state`` record of published state ``msg`` at monotonic ``now``."""
        self.recorder.log_record(
            "/state",
            {
                "mission_state": msg.mission_state,
                "position_m": [float(x) for x in msg.position_m],
                "velocity_m_s": [float(x) for x in msg.velocity_m_s],
                "flight_mode": msg.flight_mode,
                "armed": msg.armed,
                "in_air": msg.in_air,
                "drops": msg.drops,
                "target_lost": msg.target_lost,
                "peers": self._inputs.peers.summary(now),
                "last_error": msg.last_error,
                "mocap": self._control.mocap_summary(),
            },
        )

    async def run(self, publisher, stop_event) -> None:
        """Publish until ``stop_event`` (a :class:`threading.Event`) is set: one :meth:`slot` per
        period, just after a control tick. ``publisher``: a Zenoh publisher on the state key.

        Each slot is a timer callback of the loop (``loop.call_at`` at the next slot's instant)
        rather than a coroutine that awaits ``asyncio.sleep``: a sleep costs the loop two turns
        per wake-up (the timer resolves a future, whose callback wakes the task on the next
        turn) and a future, a timer and a task step each time; the callback is one timer and one
        turn. What a slot raises outside its own guard ends this coroutine with that exception,
        as it did when the slots ran in it; cancelling it cancels the next slot."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        period = self.period_s
        quiet = getattr(self._control, "quiet_slot_s", None)
        clock = time.monotonic  # the loop's own clock (loop.time()) on every platform we run on
        handle = None

        def turn() -> None:
            nonlocal handle
            if done.done():
                return
            try:
                if stop_event.is_set():
                    done.set_result(None)
                    return
                t0 = clock()
                self.slot(publisher)
                # just after a control tick (see ControlLoop.quiet_slot_s), not at a random phase
                wake_s = t0 + period if quiet is None else quiet(t0 + period)
                handle = loop.call_at(max(wake_s, clock()), turn)
            except Exception as exc:  # the caller of run() gets it
                done.set_exception(exc)

        try:
            turn()
            await done
        finally:
            if handle is not None:
                handle.cancel()
