"""The MAVSDK 4 link to one autopilot (PX4 or ArduPilot). The only module that imports mavsdk.

Three kinds of call, kept apart on purpose (docs/platform.md#calls-threads-and-subscriptions):

- **Setpoint path** (:meth:`AutopilotLink.send_attitude`, :meth:`forward_mocap`): the plugin's
  synchronous call, straight into libmavsdk (microseconds), from whichever thread runs the
  control loop. Never through an executor: MAVSDK's asyncio wrappers send every call through
  the shared default thread pool, which slow commands can hold for seconds.
- **Commands** (arm, offboard start/stop, land, hold, disarm, mode) and **parameter reads**
  (:meth:`AutopilotLink.read_params`, the pre-flight offboard-loss check): ``await``-able
  through the ``mavsdk.asyncio`` plugins, for the mission supervisor.
- **Failsafe commands** (:meth:`failsafe_sync`): the same commands as blocking synchronous calls,
  for the safety thread, which must work while the event loop or the pool is busy.

Telemetry (armed, in air, landed state, health, flight mode, attitude, velocity) arrives by
callbacks on MAVSDK's threads and is kept as latest values only (no queues: a slow reader must
never read stale data).
The flight mode and the armed flag are taken from the autopilot's HEARTBEAT (``custom_mode``,
``base_mode``) so that PX4 and ArduPilot (whose GUIDED_NOGPS MAVSDK does not name) are handled
the same way, and so that both change together with ``heartbeat_s``: the three are one
:class:`Heartbeat`, replaced at once, which a reader takes in one read.

At discovery the daemon asks for the HEARTBEAT and EXTENDED_SYS_STATE at once
(MAV_CMD_REQUEST_MESSAGE) instead of waiting for their next periodic send: MAVSDK finds the
autopilot by its first heartbeat but subscriptions made afterwards only see the next one, sent
a second later. An autopilot that does not answer the request costs nothing but that wait.

Also at discovery the daemon sets the intervals of the streams it reads to the rates it needs
(:data:`STREAM_RATES_HZ`, MAV_CMD_SET_MESSAGE_INTERVAL) and turns off on this link the streams
of PX4's onboard set nobody here reads (:data:`STREAMS_UNREAD`): every message received costs
libmavsdk's threads a parse and a hand-over, and each telemetry callback takes the GIL. The
commands go out without waiting for their acknowledgements (those arrive on MAVSDK's threads)
and change nothing else when refused or not answered: the autopilot keeps its own rates, which
the daemon copes with as before. A refused rate the daemon needs is a warning; the refused off
requests are one info line (docs/platform.md#stream-rates).

Frames: everything given to this module is ENU/FLU (see :mod:`flightd.geometry.frames`); the
conversion to NED/FRD happens here, with that module.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from dataclasses import dataclass

from flightd.geometry import frames
from flightd.numeric import all_finite

log = logging.getLogger("flightd.autopilot")

#: s, no message from the autopilot for this long: the link counts as lost. The attitude stream
#: (:data:`STREAM_RATES_HZ`) sends several messages within this time and the other streams add
#: theirs, so a healthy link never stays silent this long.
LINK_TIMEOUT_S = 0.5

#: MAVLink message ids; HEARTBEAT and EXTENDED_SYS_STATE are asked for at discovery (what the
#: daemon needs before it judges armed / in air)
MSG_ID_HEARTBEAT = 0
MSG_ID_EXTENDED_SYS_STATE = 245
MSG_ID_SYS_STATUS = 1
MSG_ID_ATTITUDE = 30
MSG_ID_ATTITUDE_QUATERNION = 31
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_GLOBAL_POSITION_INT = 33
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_CMD_DO_SET_MODE = 176
#: HEARTBEAT base_mode bit: motors armed
MAV_MODE_FLAG_SAFETY_ARMED = 128

#: the streams of PX4's onboard set (``mavlink start -m onboard``) that nothing here reads:
#: flightd's :class:`Telemetry` subscribes to none of them and MAVSDK derives nothing the daemon
#: uses from them (MAVSDK's attitude comes from ATTITUDE_QUATERNION, its velocity from
#: GLOBAL_POSITION_INT, its health from SYS_STATUS; the daemon's position is the mocap's).
#: Turned off at discovery (docs/platform.md#stream-rates). Message id -> name.
STREAMS_UNREAD: dict[int, str] = {
    MSG_ID_ATTITUDE: "ATTITUDE",
    MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    2: "SYSTEM_TIME",
    36: "SERVO_OUTPUT_RAW",
    74: "VFR_HUD",
    83: "ATTITUDE_TARGET",
    85: "POSITION_TARGET_LOCAL_NED",
    105: "HIGHRES_IMU",
    141: "ALTITUDE",
    147: "BATTERY_STATUS",
    230: "ESTIMATOR_STATUS",
    231: "WIND_COV",
    331: "ODOMETRY",
    340: "UTM_GLOBAL_POSITION",
}

#: Hz per MAVLink message id, asked for on this link at discovery; None turns the stream off.
#: The attitude feeds the mocap cross-check (its tilt) and is the link's liveness: its period
#: stays a small fraction of LINK_TIMEOUT_S, and its age a small part of the tilt the cross-check
#: tolerates (docs/platform.md#stream-rates). GLOBAL_POSITION_INT is where MAVSDK takes
#: ``velocity_ned`` from (the cross-check's velocity); SYS_STATUS carries the pre-arm health,
#: EXTENDED_SYS_STATE in air and the landed state. Every stream of :data:`STREAMS_UNREAD` is
#: turned off. The HEARTBEAT and HOME_POSITION keep the autopilot's rates (MAVSDK relies on both).
STREAM_RATES_HZ: dict[int, float | None] = {
    MSG_ID_ATTITUDE_QUATERNION: 20.0,
    MSG_ID_GLOBAL_POSITION_INT: 10.0,
    MSG_ID_SYS_STATUS: 2.0,
    MSG_ID_EXTENDED_SYS_STATE: 2.0,
    **{msg_id: None for msg_id in STREAMS_UNREAD},
}


#: a stream turned off only once the autopilot has accepted the one that replaces it: MAVSDK's
#: attitude comes from ATTITUDE_QUATERNION, and an autopilot that will not stream that at the
#: asked rate (one that does not know it) must keep the Euler ATTITUDE it does stream
STREAM_REPLACED_BY: dict[int, int] = {MSG_ID_ATTITUDE: MSG_ID_ATTITUDE_QUATERNION}


def interval_us(rate_hz: float | None) -> int:
    """SET_MESSAGE_INTERVAL's param2 for a rate: the period in us, -1 for off (None)."""
    return -1 if rate_hz is None else round(1e6 / rate_hz)


# PX4 custom_mode = main << 16 | sub << 24
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LOITER = 3
PX4_SUB_LAND = 6
# ArduCopter modes
APM_GUIDED = 4
APM_LAND = 9
APM_BRAKE = 17
APM_GUIDED_NOGPS = 20
APM_MODE_NAMES = {
    0: "STABILIZE",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
    20: "GUIDED_NOGPS",
}
PX4_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
PX4_AUTO_SUB_NAMES = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND"}


def mode_name(autopilot: str, custom_mode: int) -> str:
    """Human name of a HEARTBEAT custom_mode: ``OFFBOARD``, ``HOLD``, ``GUIDED_NOGPS``, ..."""
    if autopilot == "ardupilot":
        return APM_MODE_NAMES.get(custom_mode, f"MODE{custom_mode}")
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    if main == PX4_MAIN_AUTO:
        return PX4_AUTO_SUB_NAMES.get(sub, f"AUTO{sub}")
    return PX4_MAIN_NAMES.get(main, f"MAIN{main}")


def is_offboard_mode(autopilot: str, custom_mode: int, guided_mode: str = "guided") -> bool:
    """Whether a HEARTBEAT custom_mode is the mode the daemon flies in."""
    if autopilot == "ardupilot":
        return custom_mode in (APM_GUIDED, APM_GUIDED_NOGPS)
    return ((custom_mode >> 16) & 0xFF) == PX4_MAIN_OFFBOARD


@dataclass(frozen=True)
class Heartbeat:
    """What one HEARTBEAT said, with its monotonic receive time ``received_s`` and the time the
    mode last changed (``mode_changed_s``, None: never seen changing)."""

    armed: bool
    custom_mode: int
    flight_mode: str
    received_s: float
    mode_changed_s: float | None


@dataclass
class Telemetry:
    """Latest autopilot telemetry. ``*_s`` are monotonic receive times (None = never).

    The heartbeat's values are one :class:`Heartbeat`, replaced in one assignment on MAVSDK's
    thread: a reader on another thread that needs several of them together (armed and the mode
    of the same heartbeat) reads :attr:`heartbeat` once; the properties below each read it
    once on their own."""

    heartbeat: Heartbeat | None = None
    in_air: bool = False
    landed_state: str = "UNKNOWN"
    armable: bool = False
    #: ``(q [w, x, y, z] FLU→ENU, monotonic receive s)``: the autopilot's own attitude (IMU), or None
    attitude: tuple[tuple[float, float, float, float], float] | None = None
    #: ``(velocity (3,) ENU m/s, monotonic receive s)``: the autopilot's velocity estimate, or None
    velocity: tuple[tuple[float, float, float], float] | None = None
    #: any message from the autopilot (heartbeat, attitude, state), the link's liveness
    link_s: float | None = None
    #: the first message after a silence longer than LINK_TIMEOUT_S (None: never silent)
    link_back_s: float | None = None
    #: the last ``in_air`` report
    in_air_s: float | None = None

    def seen(self, now_s: float) -> None:
        """A message from the autopilot arrived at ``now_s`` (monotonic)."""
        if self.link_s is not None and now_s - self.link_s > LINK_TIMEOUT_S:
            self.link_back_s = now_s
        self.link_s = now_s

    def lost(self, now_s: float) -> bool:
        """Nothing came from the autopilot for LINK_TIMEOUT_S (False before the first message:
        not connected is not lost)."""
        return self.link_s is not None and now_s - self.link_s > LINK_TIMEOUT_S

    def in_air_current(self) -> bool:
        """``in_air`` was reported since the link last came back: an older report may predate
        what the autopilot did meanwhile (its offboard-loss failsafe may have landed it)."""
        if self.in_air_s is None:
            return False
        return self.link_back_s is None or self.in_air_s >= self.link_back_s

    @property
    def armed(self) -> bool:
        hb = self.heartbeat
        return hb is not None and hb.armed

    @property
    def custom_mode(self) -> int | None:
        hb = self.heartbeat
        return None if hb is None else hb.custom_mode

    @property
    def flight_mode(self) -> str:
        hb = self.heartbeat
        return "" if hb is None else hb.flight_mode

    @property
    def heartbeat_s(self) -> float | None:
        hb = self.heartbeat
        return None if hb is None else hb.received_s

    @property
    def mode_changed_s(self) -> float | None:
        hb = self.heartbeat
        return None if hb is None else hb.mode_changed_s

    def offboard(self, autopilot: str) -> bool:
        hb = self.heartbeat
        return hb is not None and is_offboard_mode(autopilot, hb.custom_mode)


class AutopilotError(RuntimeError):
    """A command the autopilot refused or did not answer; the message says which and why."""


class AutopilotLink:
    """One vehicle's MAVSDK connection. ``url``: e.g. ``udpin://127.0.0.1:14541``; ``sysid``: the
    vehicle's MAVLink system id (our own MAVSDK instance uses it too, as a companion computer)."""

    def __init__(self, url: str, sysid: int, autopilot: str = "px4", guided_mode: str = "guided"):
        self.url = url
        self.sysid = int(sysid)
        self.autopilot = autopilot
        self.guided_mode = guided_mode
        self.telemetry = Telemetry()
        self._mavsdk = None
        self._system = None
        self._offboard = None  # OffboardAsync; ._plugin is the synchronous plugin (same instance)
        self._action = None
        self._telemetry_plugin = None
        self._mocap = None
        self._direct = None
        self._param = None
        self._lock = threading.Lock()
        #: setpoints handed to MAVSDK while the link was up (they may arrive)
        self.setpoints_sent = 0
        #: setpoints handed to MAVSDK while nothing came from the autopilot for LINK_TIMEOUT_S:
        #: not counted as sent, since nothing says they arrive
        self.setpoints_unconfirmed = 0
        self.setpoint_errors = 0
        self.mocap_forwarded = 0
        #: MAVLink message id -> what the autopilot answered to its interval request: "accepted",
        #: or why not (written on MAVSDK's threads when the answer arrives)
        self.stream_results: dict[int, str] = {}
        #: streams whose request waits for the answer about their replacement
        self._pending_rates: dict[int, float | None] = {}
        #: the off requests of the last :meth:`set_stream_rates` whose outcome is reported in one
        #: info line once all are known (None: reported, or nothing asked off)
        self._off_asked: frozenset[int] | None = None
        self._summary_lock = threading.Lock()
        self._closed = False
        #: held while an answer sends a held-back stream, and by close() setting ``_closed``
        self._answer_lock = threading.RLock()
        #: the setpoint path's calls into libmavsdk, for the current offboard plugin
        self._calls: _DirectCalls | _WrapperCalls | None = None
        #: how those calls are made: :class:`_DirectCalls`, or MAVSDK's public wrappers
        #: (:class:`_WrapperCalls`) where this MAVSDK is not built as ``_DirectCalls`` expects
        self._calls_kind: type = _DirectCalls

    # -- connection -----------------------------------------------------------------------------

    async def connect(self, timeout_s: float) -> bool:
        """Add the connection and wait for the autopilot; True once connected and plugins built."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.mocap import Mocap
        from mavsdk.plugins.telemetry import Telemetry as SyncTelemetry

        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        cfg.system_id = self.sysid
        self._mavsdk = Mavsdk(cfg)
        await self._mavsdk.add_any_connection(self.url)
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            return False
        self._system = system
        raw = system._system
        self._offboard = OffboardAsync(system)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        self._telemetry_plugin = SyncTelemetry(raw)
        self._mocap = Mocap(raw)
        self._direct = MavlinkDirect(raw)
        t = self._telemetry_plugin
        t.subscribe_in_air(self._on_in_air)
        t.subscribe_landed_state(self._on_landed)
        t.subscribe_health(self._on_health)
        t.subscribe_attitude_quaternion(self._on_attitude)
        t.subscribe_velocity_ned(self._on_velocity)
        self._direct.subscribe_message("HEARTBEAT", self._on_heartbeat)
        for msg_id in (MSG_ID_HEARTBEAT, MSG_ID_EXTENDED_SYS_STATE):
            self.request_message(msg_id)
        self.set_stream_rates(STREAM_RATES_HZ)
        self._setpoint_calls()  # on the ground, before any setpoint: a MAVSDK that differs shows now
        return True

    def set_stream_rates(self, rates_hz: dict[int, float | None]) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each ``msg_id: Hz`` (None: off), not waiting: each
        answer lands in :attr:`stream_results`. A refused or unanswered *rate* is logged as a
        warning (the autopilot then keeps streaming at its own rate; nothing else depends on
        it); the *off* requests that were refused (an autopilot that does not know a message
        answers UNSUPPORTED) or not answered are listed together in one info line once every
        one of them has its outcome. A stream of :data:`STREAM_REPLACED_BY` is asked for only
        once its replacement is accepted (from the answer's callback); if that is refused, it
        is kept and listed with its reason."""
        # Which streams go now is settled before the first is sent: an answer arrives on
        # MAVSDK's thread and takes its dependents out of the pending set, possibly while this
        # loop still runs, and a dependent must then not be sent here as well.
        now = [(m, hz) for m, hz in rates_hz.items() if STREAM_REPLACED_BY.get(m) not in rates_hz]
        self._pending_rates = {m: hz for m, hz in rates_hz.items() if STREAM_REPLACED_BY.get(m) in rates_hz}
        off = frozenset(m for m, hz in rates_hz.items() if hz is None)
        for m in off:
            self.stream_results.pop(m, None)
        self._off_asked = off or None
        for msg_id, hz in now:
            self._send_interval(msg_id, hz)

    def _send_interval(self, msg_id: int, hz: float | None) -> None:
        cmd = self._command_long(MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), float(interval_us(hz)))
        try:
            self._direct.send_command_async(cmd, self._on_interval_ack, (msg_id, hz))
        except Exception as exc:  # MavlinkDirectError, a destroyed plugin: the default rates stay
            self._stream_refused(msg_id, hz, f"not sent: {exc}")
            self._answer_dependents(msg_id)

    def _on_interval_ack(self, result, ack, ud):
        msg_id, hz = ud
        if getattr(result, "name", str(result)) != "SUCCESS":
            self._stream_refused(msg_id, hz, f"no answer ({getattr(result, 'name', result)})")
        else:
            try:
                mav_result = int(json.loads(ack.fields_json or "{}").get("result", -1))
            except (ValueError, TypeError, AttributeError):
                mav_result = -1
            if mav_result != MAV_RESULT_ACCEPTED:
                self._stream_refused(msg_id, hz, f"refused (MAV_RESULT {mav_result})")
            else:
                self._stream_answered(msg_id, hz, "accepted")
        self._answer_dependents(msg_id)

    def _answer_dependents(self, msg_id: int) -> None:
        """The streams waiting for ``msg_id``'s answer: asked for now if it was accepted, else
        kept (any thread)."""
        for m in [m for m in list(self._pending_rates) if STREAM_REPLACED_BY.get(m) == msg_id]:
            try:
                m_hz = self._pending_rates.pop(m)
            except KeyError:  # answered on another thread meanwhile
                continue
            if self.stream_results.get(msg_id) == "accepted":
                # An answer runs on MAVSDK's thread, close() on the event loop: the look at
                # _closed and the send under the lock close() takes to set it, so no send starts
                # on a plugin that close() destroys (reentrant: a send that fails answers here).
                with self._answer_lock:
                    if self._closed:
                        self._stream_answered(m, m_hz, "not asked: the link was closed")
                        continue
                    self._send_interval(m, m_hz)
            else:
                why = f"not asked: stream {msg_id}, which replaces it, was not accepted"
                self._stream_refused(m, m_hz, why)

    def _stream_refused(self, msg_id: int, hz: float | None, why: str) -> None:
        if hz is not None:
            log.warning(
                "autopilot stream %d at %g Hz: %s; it keeps the autopilot's own rate", msg_id, hz, why
            )
        self._stream_answered(msg_id, hz, why)

    def _stream_answered(self, msg_id: int, hz: float | None, result: str) -> None:
        """Records ``result`` for ``msg_id`` (any thread); once every off request has one, the
        refused ones are logged in one info line (a stream the daemon does not read, left on,
        costs CPU only)."""
        self.stream_results[msg_id] = result
        if hz is not None:
            return
        with self._summary_lock:
            asked = self._off_asked
            if asked is None or any(m not in self.stream_results for m in asked):
                return
            self._off_asked = None
        left = {m: self.stream_results[m] for m in sorted(asked) if self.stream_results[m] != "accepted"}
        if left:
            listed = ", ".join(f"{m} {STREAMS_UNREAD.get(m, '?')}: {why}" for m, why in left.items())
            log.info(
                "autopilot streams not read here left at the autopilot's own rates (%d of %d asked off): %s",
                len(left),
                len(asked),
                listed,
            )

    def request_message(self, msg_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE for ``msg_id``, not waiting for the acknowledgement (the
        message itself is the answer; without it the periodic one comes later)."""
        try:
            self._direct.send_message(self._command_long(MAV_CMD_REQUEST_MESSAGE, float(msg_id)))
        except Exception as exc:  # MavlinkDirectError: the periodic message still comes
            log.debug("request for MAVLink message %d not sent: %s", msg_id, exc)

    def _command_long(self, command: int, *params: float):
        """A COMMAND_LONG to the autopilot (component 1) with ``params`` (the rest 0)."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        fields = {"target_system": self.sysid, "target_component": 1, "command": command, "confirmation": 0}
        for k in range(7):
            fields[f"param{k + 1}"] = float(params[k]) if k < len(params) else 0.0
        return MavlinkMessage("COMMAND_LONG", self.sysid, 191, self.sysid, 1, json.dumps(fields))

    def link_age_s(self, now_s: float) -> float:
        """s since the last message from the autopilot (inf: none yet)."""
        seen = self.telemetry.link_s
        return math.inf if seen is None else now_s - seen

    def link_lost(self, now_s: float | None = None) -> bool:
        """Nothing came from the autopilot for LINK_TIMEOUT_S (False before the first message:
        not connected is not lost)."""
        return self.telemetry.lost(time.monotonic() if now_s is None else now_s)

    def _on_in_air(self, v, _ud=None):
        tel = self.telemetry
        tel.in_air = bool(v)
        now = time.monotonic()
        tel.seen(now)
        tel.in_air_s = now

    def _on_landed(self, v, _ud=None):
        self.telemetry.landed_state = getattr(v, "name", str(v))

    def _on_health(self, h, _ud=None):
        self.telemetry.armable = bool(getattr(h, "is_armable", False))

    # The two callbacks below run at the streams' rates on MAVSDK's threads, each holding the GIL
    # while it runs: plain floats, one clock read, no arrays.

    def _on_attitude(self, q, _ud=None):
        # the attitude stream is the link's liveness too, whatever it carries
        now = time.monotonic()
        self.telemetry.seen(now)
        try:
            q_ned = (float(q.w), float(q.x), float(q.y), float(q.z))
        except (AttributeError, TypeError, ValueError):
            return
        if not all_finite(q_ned):
            return
        self.telemetry.attitude = (frames.attitude_ned_frd_to_enu_flu_wxyz(q_ned), now)

    def _on_velocity(self, v, _ud=None):
        now = time.monotonic()
        self.telemetry.seen(now)
        try:
            v_ned = (float(v.north_m_s), float(v.east_m_s), float(v.down_m_s))
        except (AttributeError, TypeError, ValueError):
            return
        if not all_finite(v_ned):
            return
        self.telemetry.velocity = (frames.ned_to_enu_xyz(v_ned), now)

    def _on_heartbeat(self, msg, _ud=None):
        if msg.system_id != self.sysid or msg.component_id != 1:
            return
        try:
            fields = json.loads(msg.fields_json)
            mode = int(fields["custom_mode"])
            base_mode = int(fields["base_mode"])
        except (ValueError, KeyError, TypeError):
            return
        tel = self.telemetry
        now = time.monotonic()
        prev = tel.heartbeat
        if prev is None or mode != prev.custom_mode:
            changed_s = now
        else:
            changed_s = prev.mode_changed_s
        armed = bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        # one assignment: the supervisor (event loop) must never see this heartbeat's armed
        # flag with the previous one's mode
        tel.heartbeat = Heartbeat(armed, mode, mode_name(self.autopilot, mode), now, changed_s)
        tel.seen(now)

    # -- setpoint path (synchronous, no executor) ------------------------------------------------

    def send_attitude(self, roll_deg: float, pitch_deg: float, yaw_deg: float, thrust_norm: float) -> None:
        """One attitude + thrust setpoint (NED Euler deg, thrust 0..1). Raises ValueError on a
        non-finite or out-of-range value: nothing is sent then; MAVSDK's ``OffboardError`` when
        the plugin refuses it, as ``Offboard.set_attitude`` does."""
        vals = (roll_deg, pitch_deg, yaw_deg, thrust_norm)
        if not all_finite(vals):
            raise ValueError(f"non-finite setpoint {vals}")
        if not 0.0 <= thrust_norm <= 1.0:
            raise ValueError(f"thrust {thrust_norm} outside 0..1")
        self._setpoint_calls().set_attitude(
            float(roll_deg), float(pitch_deg), float(yaw_deg), float(thrust_norm)
        )
        if self.link_lost():
            self.setpoints_unconfirmed += 1
        else:
            self.setpoints_sent += 1

    def _setpoint_calls(self) -> _DirectCalls:
        """The setpoint path's calls for the current offboard plugin (made at first use, and
        again when :meth:`release_offboard` replaced the plugin)."""
        plugin = self._offboard._plugin
        calls = self._calls
        if calls is None or calls.offboard is not plugin:
            try:
                calls = self._calls_kind(plugin, self._mocap)
            except (AttributeError, ImportError, TypeError) as exc:
                if self._calls_kind is _WrapperCalls:
                    raise
                log.warning(
                    "MAVSDK's plugins are not built as the setpoint path's direct calls expect "
                    "(%s: %s); setpoints and poses go through MAVSDK's own wrappers",
                    type(exc).__name__,
                    exc,
                )
                self._calls_kind = _WrapperCalls
                calls = _WrapperCalls(plugin, self._mocap)
            self._calls = calls
        return calls

    def forward_mocap(self, stamp_s: float, position_enu_m, q_enu_flu) -> None:
        """Self pose (ENU position (3,), FLU→ENU ``[w, x, y, z]``; arrays or tuples) to the
        autopilot as VISION_POSITION_ESTIMATE (NED, FRD Euler rad, covariance unknown). Raises
        ValueError on a non-finite pose (nothing sent); MAVSDK's ``MocapError`` when the plugin
        refuses it, as ``Mocap.set_vision_position_estimate`` does."""
        x, y, z = frames.enu_to_ned_xyz(position_enu_m)
        roll_deg, pitch_deg, yaw_deg = frames.attitude_to_euler_ned_deg(q_enu_flu)
        vals = (x, y, z, roll_deg, pitch_deg, yaw_deg)
        if not all_finite(vals):
            raise ValueError("non-finite mocap pose")
        self._setpoint_calls().set_vision_position(
            int(stamp_s * 1e6),
            float(x),
            float(y),
            float(z),
            math.radians(roll_deg),
            math.radians(pitch_deg),
            math.radians(yaw_deg),
        )
        self.mocap_forwarded += 1

    # -- commands (asyncio) ----------------------------------------------------------------------

    async def arm(self) -> None:
        await self._call("arm", self._action.arm)

    async def disarm(self) -> None:
        await self._call("disarm", self._action.disarm)

    async def land(self) -> None:
        await self._call("land", self._action.land)

    async def hold(self) -> None:
        await self._call("hold", self._action.hold)

    async def start_offboard(self) -> None:
        """Switch to offboard (PX4) or GUIDED/GUIDED_NOGPS (ArduPilot). A setpoint must be set first."""
        await self._call("offboard start", self._offboard.start)
        if self.autopilot == "ardupilot" and self.guided_mode == "guided_nogps":
            await asyncio.get_running_loop().run_in_executor(None, self._set_mode_sync, APM_GUIDED_NOGPS)

    async def stop_offboard(self) -> None:
        await self._call("offboard stop", self._offboard.stop)

    async def read_params(self, specs, timeout_s: float = 10.0) -> dict[str, float | int]:
        """Read autopilot parameters over MAVSDK's param plugin: ``specs`` is a sequence of
        ``(name, "float" | "int")``; returns name -> value. Raises :class:`AutopilotError` naming
        the parameter that could not be read (unknown, wrong type, no answer within
        ``timeout_s``)."""
        if self._param is None:
            raise AutopilotError("parameter read: not connected")
        out: dict[str, float | int] = {}
        for name, kind in specs:
            get = self._param.get_param_int if kind == "int" else self._param.get_param_float
            try:
                value = await asyncio.wait_for(get(name), timeout_s)
            except TimeoutError:
                raise AutopilotError(f"{name} could not be read: no answer within {timeout_s:g} s") from None
            except Exception as exc:  # MAVSDK's ParamError names the result (NOT_FOUND, WRONG_TYPE, ...)
                raise AutopilotError(f"{name} could not be read: {exc}") from exc
            out[name] = int(value) if kind == "int" else float(value)
        return out

    async def _call(self, what: str, fn) -> None:
        try:
            await fn()
        except Exception as exc:  # MAVSDK raises its plugin errors; callers get one type
            raise AutopilotError(f"{what} failed: {exc}") from exc

    def _set_mode_sync(self, custom_mode: int) -> None:
        """DO_SET_MODE through MavlinkDirect (MAVSDK never asks for GUIDED_NOGPS itself)."""
        ack = self._direct.send_command(self._command_long(MAV_CMD_DO_SET_MODE, 1.0, float(custom_mode)))
        result = json.loads(ack.fields_json or "{}").get("result", -1)
        if result != 0:
            raise AutopilotError(f"set mode {custom_mode} refused (MAV_RESULT {result})")

    # -- failsafe (blocking, for the safety thread) ---------------------------------------------

    def failsafe_sync(self, action: str) -> str:
        """Stop offboard and command ``action`` ("land" or "hold"), blocking. Returns what was done.

        Each step is tried even when the one before fails (the vehicle must get the command)."""
        done = []
        with self._lock:
            try:
                self._offboard._plugin.stop()
                done.append("offboard stopped")
            except Exception as exc:
                done.append(f"offboard stop failed: {exc}")
            try:
                if action == "land":
                    self._action._plugin.land()
                    done.append("land commanded")
                elif self.autopilot == "px4":
                    self._action._plugin.hold()
                    done.append("hold commanded")
                else:
                    done.append("BRAKE (ArduPilot hold) commanded by offboard stop")
            except Exception as exc:
                done.append(f"{action} failed: {exc}")
        return "; ".join(done)

    def release_offboard(self) -> None:
        """Stop every setpoint of ours without a mode command (someone else flies now).

        MAVSDK re-sends the last setpoint at 20 Hz on its own, even after the pilot switched
        mode; ``offboard.stop()`` would end that but also command HOLD, fighting the pilot. So the
        offboard plugin is destroyed (which ends its re-send timer) and a fresh one, holding no
        setpoint, takes its place for a later flight."""
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        with self._lock:
            old = self._offboard
            if old is None or self._system is None:
                return
            old._plugin.destroy()
            self._offboard = OffboardAsync(self._system)

    def offboard_active(self) -> bool:
        return bool(self._offboard is not None and self._offboard._plugin.is_active())

    async def close(self) -> None:
        if self._closed:
            return
        with self._answer_lock:  # no answer's send after this (see _answer_dependents)
            self._closed = True
        if self._mavsdk is not None:
            self._mavsdk.destroy()


class _WrapperCalls:
    """The setpoint path's two calls through MAVSDK's public wrappers
    (``Offboard.set_attitude``, ``Mocap.set_vision_position_estimate``): what
    :class:`_DirectCalls` does, with a Python object and its C struct built per call. Used where
    this MAVSDK is not built as :class:`_DirectCalls` expects. Same arguments, same errors."""

    def __init__(self, offboard, mocap):
        from mavsdk.plugins import mocap as mocap_mod
        from mavsdk.plugins import offboard as offboard_mod

        self.offboard = offboard
        self.mocap = mocap
        self._ob = offboard_mod
        self._mc = mocap_mod

    def set_attitude(self, roll_deg: float, pitch_deg: float, yaw_deg: float, thrust: float) -> None:
        """``Offboard.set_attitude(Attitude(roll_deg, pitch_deg, yaw_deg, thrust))``."""
        self.offboard.set_attitude(self._ob.Attitude(roll_deg, pitch_deg, yaw_deg, thrust))

    def set_vision_position(
        self,
        time_usec: int,
        x_m: float,
        y_m: float,
        z_m: float,
        roll_rad: float,
        pitch_rad: float,
        yaw_rad: float,
    ) -> None:
        """``Mocap.set_vision_position_estimate`` of a NED position, FRD Euler angles and an
        unknown covariance."""
        mc = self._mc
        self.mocap.set_vision_position_estimate(
            mc.VisionPositionEstimate(
                time_usec,
                mc.PositionBody(x_m, y_m, z_m),
                mc.AngleBody(roll_rad, pitch_rad, yaw_rad),
                mc.Covariance([math.nan]),
            )
        )


class _DirectCalls:
    """The setpoint path's two calls into libmavsdk, made as MAVSDK's own wrappers make them
    (``Offboard.set_attitude``, ``Mocap.set_vision_position_estimate``: the same C function,
    the same handle check, the same result check and error type), but through one C struct
    each, filled in place: the wrappers build a Python object and its C struct (and the
    covariance's array) on every call. The only code here that depends on how MAVSDK's
    wrappers are built: where a MAVSDK is built otherwise, making one raises (at discovery,
    on the ground) and the link takes :class:`_WrapperCalls` instead, with a warning.
    ``tests/test_autopilot_link.py`` checks against the simulator that a setpoint and a pose
    arrive with their values through either.

    ``offboard``: the synchronous offboard plugin (``OffboardAsync._plugin``); ``mocap``: the
    mocap plugin (or None). Any thread; the setpoint path is one thread's (the control thread).
    """

    def __init__(self, offboard, mocap):
        import ctypes

        from mavsdk.plugins.mocap import mocap as mocap_mod
        from mavsdk.plugins.offboard import offboard as offboard_mod

        self.offboard = offboard
        self.mocap = mocap
        self._ob = offboard_mod
        self._mc = mocap_mod
        self._att = offboard_mod.AttitudeCStruct()
        self._set_att = offboard_mod._cmavsdk_lib.mavsdk_offboard_set_attitude
        # bound here so that a MAVSDK built otherwise fails now, not at a setpoint
        self._ob_handle = offboard._require_handle
        self._mc_handle = None if mocap is None else mocap._require_handle
        self._att_ok = int(offboard_mod.OffboardResult.SUCCESS)
        vpe = mocap_mod.VisionPositionEstimateCStruct()
        # covariance unknown: one NaN, as MAVSDK documents it; the array lives as long as the struct
        self._cov = (ctypes.c_float * 1)(math.nan)
        vpe.pose_covariance.covariance_matrix = self._cov
        vpe.pose_covariance.covariance_matrix_size = 1
        vpe.reset_counter = 0
        self._vpe = vpe
        self._pb = vpe.position_body  # views into vpe's memory
        self._ab = vpe.angle_body
        self._set_vpe = mocap_mod._cmavsdk_lib.mavsdk_mocap_set_vision_position_estimate
        self._vpe_ok = int(mocap_mod.MocapResult.SUCCESS)

    def set_attitude(self, roll_deg: float, pitch_deg: float, yaw_deg: float, thrust: float) -> None:
        """``Offboard.set_attitude(Attitude(roll_deg, pitch_deg, yaw_deg, thrust))``."""
        c = self._att
        c.roll_deg = roll_deg
        c.pitch_deg = pitch_deg
        c.yaw_deg = yaw_deg
        c.thrust_value = thrust
        code = self._set_att(self._ob_handle(), c)
        if code != self._att_ok:
            ob = self._ob
            raise ob.OffboardError(
                ob.OffboardResult(code), "set_attitude()", ob.Attitude(roll_deg, pitch_deg, yaw_deg, thrust)
            )

    def set_vision_position(
        self,
        time_usec: int,
        x_m: float,
        y_m: float,
        z_m: float,
        roll_rad: float,
        pitch_rad: float,
        yaw_rad: float,
    ) -> None:
        """``Mocap.set_vision_position_estimate`` of a NED position, FRD Euler angles and an
        unknown covariance."""
        c = self._vpe
        c.time_usec = time_usec
        pb = self._pb
        pb.x_m = x_m
        pb.y_m = y_m
        pb.z_m = z_m
        ab = self._ab
        ab.roll_rad = roll_rad
        ab.pitch_rad = pitch_rad
        ab.yaw_rad = yaw_rad
        code = self._set_vpe(self._mc_handle(), c)
        if code != self._vpe_ok:
            mc = self._mc
            est = mc.VisionPositionEstimate(
                time_usec,
                mc.PositionBody(x_m, y_m, z_m),
                mc.AngleBody(roll_rad, pitch_rad, yaw_rad),
                mc.Covariance([math.nan]),
            )
            raise mc.MocapError(mc.MocapResult(code), "set_vision_position_estimate()", est)
