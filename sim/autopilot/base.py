"""The simulated autopilot both flavours share: its state (modes, arming, setpoints, parameters)
and the per-tick order that ties the pieces together. Runs on the simulator's real-time thread:
:meth:`Autopilot.control`, :meth:`Autopilot.after_step` and :meth:`Autopilot.emit_telemetry`
inside ``World.step``, :meth:`Autopilot.handle` from ``World.poll_io`` between ticks.

The jobs live in modules of their own, composed here:

- :mod:`sim.autopilot.commands`: COMMAND_LONG/INT and SET_MODE dispatch;
- :mod:`sim.autopilot.param_protocol`: the parameter protocol;
- :mod:`sim.autopilot.telemetry`: the stream schedule and the message builders;
- :mod:`sim.autopilot.attitude_sensor`: the gyro/AHRS noise the attitude telemetry carries;
- :mod:`sim.autopilot.setpoints`: offboard setpoints and vision poses parsed into ENU/FLU;
- :mod:`sim.autopilot.guidance`: the guidance laws of the modes (pure);
- :mod:`sim.autopilot.contact`: ground contact and crash detection (pure);
- :mod:`sim.autopilot.arming`: pre-arm checks and auto-disarm (pure).

Flavours (:mod:`sim.autopilot.px4`, :mod:`sim.autopilot.ardupilot`) name their modes, encode
them on the wire, and add their own rules (offboard entry and loss, thrust semantics).

Frames: the vehicle lives in ENU/FLU; every MAVLink field is NED/FRD and goes through
:mod:`flightd.geometry.frames`. Times are simulation seconds (``t_s``), advanced by the world's tick.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mav

from flightd.control.attitude import limit_yaw_error
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from sim.autopilot import commands, telemetry
from sim.autopilot.arming import FORCE_MAGIC, auto_disarm_reason, prearm_failure
from sim.autopilot.attitude_sensor import AttitudeSensor
from sim.autopilot.commands import HANDLERS
from sim.autopilot.contact import DEFAULT_CRASH_SPEED_M_S, LandDetector, crash_reason
from sim.autopilot.guidance import (
    GUIDANCE_HZ,
    IDLE,
    MAX_YAW_ERROR_RAD,
    BodyRateReference,
    Command,
    Guidance,
    stop_point_m,
)
from sim.autopilot.param_protocol import ParamServer
from sim.autopilot.params import THRUST_CURVE_PARAM, ParamSpec, params_for
from sim.autopilot.setpoints import (
    AttitudeSetpoint,
    PositionSetpoint,
    Rejected,
    finite,
    parse_attitude_target,
    parse_odometry,
    parse_position_target,
    parse_vision,
)
from sim.position_control import AutopilotPositionControl, own_position_controller
from sim.vehicle import SimVehicle, yaw_enu_rad

__all__ = [
    "FORCE_MAGIC",
    "GUIDANCE_HZ",
    "HANDLERS",
    "MAX_YAW_ERROR_RAD",
    "SEV_CRITICAL",
    "AttitudeSetpoint",
    "Autopilot",
    "ModeSpec",
    "PositionSetpoint",
    "finite",
]

SEV_CRITICAL = mav.MAV_SEVERITY_CRITICAL
SEV_WARNING = mav.MAV_SEVERITY_WARNING
SEV_NOTICE = mav.MAV_SEVERITY_NOTICE
SEV_INFO = mav.MAV_SEVERITY_INFO


@dataclass(frozen=True)
class ModeSpec:
    """A flight mode: its name, what it flies (``kind``) and whether it needs a position estimate.

    kinds: 'manual' (level, hold climb rate 0), 'position' (hold a point), 'takeoff', 'land',
    'rtl', 'offboard' (PX4 attitude setpoints), 'guided' (ArduPilot GUIDED / GUIDED_NOGPS).
    """

    name: str
    kind: str
    needs_position: bool


class Autopilot:
    """Base of a simulated autopilot bound to one :class:`SimVehicle` and one MAVLink endpoint.

    Call order per physics tick: :meth:`control` (what to fly), the vehicle's physics step,
    :meth:`after_step` (land/crash detection, failsafes), :meth:`emit_telemetry`. Incoming
    MAVLink arrives through :meth:`handle` between ticks.
    """

    FLAVOUR = "base"
    MAV_AUTOPILOT = mav.MAV_AUTOPILOT_GENERIC
    BYTEWISE_PARAMS = False
    MODES: ClassVar[dict[str, ModeSpec]] = {}
    BOOT_MODE = ""
    HOLD_MODE = ""
    LAND_MODE = ""
    ALIASES: ClassVar[dict[str, str]] = {}
    ARM_PREFIX = "Arming denied"
    FLIGHT_SW_VERSION = 0
    PARAM_TABLE: ClassVar[dict[str, ParamSpec]] = {}
    #: the flavour's parameters for the reported hover thrust and the vision fusion delay [ms]
    HOVER_THRUST_PARAM = ""
    VISION_DELAY_PARAM = ""

    def __init__(
        self,
        vehicle: SimVehicle,
        sysid: int,
        send,
        *,
        params: dict | None = None,
        telemetry_hz: dict | None = None,
        home_lla=(47.397742, 8.545594, 488.0),
        attitude_sensor: AttitudeSensor | None = None,
    ):
        self.v = vehicle
        self.sysid = sysid
        self._send = send
        self.t_s = 0.0
        # the vehicle's own inner loop brings its gains, limits and thrust curve as parameters
        self.PARAM_TABLE = params_for(self.FLAVOUR, vehicle.inner_loop)
        self.params: dict[str, float | int] = {n: s.default for n, s in self.PARAM_TABLE.items()}
        curve_param = THRUST_CURVE_PARAM.get(vehicle.inner_loop)
        if curve_param in self.PARAM_TABLE:
            self.params[curve_param] = self.PARAM_TABLE[curve_param].check(vehicle.af.thrust_curve_fac)
        self._init_params(vehicle)
        for n, val in (params or {}).items():
            self.params[n] = self.PARAM_TABLE[n].check(val)
        self.param_server = ParamServer(
            self.PARAM_TABLE,
            self.params,
            bytewise=self.BYTEWISE_PARAMS,
            send=self.send,
            on_stored=self._on_param_stored,
            on_rejected=self._on_param_rejected,
        )
        self._configure_plant()
        self.guide = Guidance(vehicle)
        self._rate_ref = BodyRateReference()
        self.home_lla = tuple(float(x) for x in home_lla)
        self.home_enu_m = vehicle.state.p_m.copy()
        self.mode = self.BOOT_MODE
        self.armed = False
        self.crashed = False
        self.contact = LandDetector.starting(vehicle.on_ground)
        self.took_off = False
        self._armed_at_s = 0.0
        self._landed_since_s = 0.0
        self.sp: AttitudeSetpoint | None = None
        self.pos_sp: PositionSetpoint | None = None
        #: which kind of offboard setpoint came last: "attitude", "position" or None
        self.sp_kind: str | None = None
        self._sp_times: deque[float] = deque(maxlen=16)
        self._hold_p_m = vehicle.state.p_m.copy()
        self._hold_yaw_rad = yaw_enu_rad(vehicle.state.q)
        self._mode_t0_s = 0.0
        self._mode_z0_m = 0.0
        #: (mode entry time [s], where LAND puts down [m, ENU]): found once per entry
        self._land_point: tuple[float, np.ndarray] | None = None
        self._takeoff_alt_m = 2.5
        self._guid_cache: Command = IDLE
        self._guid_next_s = 0.0
        self._warned: set[str] = set()
        #: what the attitude telemetry reports (noise by default, seeded per vehicle)
        self.attitude_sensor = attitude_sensor if attitude_sensor is not None else AttitudeSensor(seed=sysid)
        self._att_cache_t_s = -1.0
        self._att_cache: tuple[list[float], list[float]] = ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        self.counters = {
            "setpoints": 0,
            "nan_setpoints": 0,
            "invalid_setpoints": 0,
            "vision": 0,
            "vision_rejected": 0,
            "commands": 0,
            "commands_denied": 0,
            "commands_unsupported": 0,
            "bad_fields": 0,
            "failsafes": 0,
            "not_for_us": 0,
            "unhandled": 0,
            #: COMMAND_LONG/INT arm requests (param1 = 1), each MAVSDK retransmission counted
            "arm_requests": 0,
            #: mode changes asked for by command (DO_SET_MODE and SET_MODE)
            "mode_requests": 0,
            #: commands dropped unanswered by ``refuse.silent``
            "commands_unanswered": 0,
        }
        #: test hooks (the simulator's ``refuse`` command): deny arming, deny entering the
        #: offboard mode (PX4 OFFBOARD / ArduPilot GUIDED*), answer no arm/disarm/mode command,
        #: or deny every SET_MESSAGE_INTERVAL (an autopilot that keeps its own stream rates)
        self.refuse = {"arm": False, "offboard": False, "silent": False, "intervals": False}
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=64)
        #: command id -> count of commands answered UNSUPPORTED (what clients ask for that we lack)
        self.unsupported_commands: dict[int, int] = {}
        self.telemetry = telemetry.TelemetrySchedule(telemetry_hz)
        #: the command flown during the last physics step (:meth:`control`)
        self.last_command: Command = IDLE

    # ----- flavour hooks ----------------------------------------------------------------
    def _init_params(self, vehicle: SimVehicle) -> None:
        """Report the airframe's hover thrust, bind the vision fusion delay to its parameter, and
        give the own position modes the integrator that learns a mis-set hover thrust
        (:mod:`sim.position_control`)."""
        spec = self.PARAM_TABLE[self.HOVER_THRUST_PARAM]
        self.params[spec.name] = min(
            spec.max_value, max(spec.min_value, round(vehicle.af.hover_thrust_norm, 4))
        )
        # the vision estimate reads its fusion delay from the parameter table at each sample
        vehicle.estimator.bind_delay(self.params, self.VISION_DELAY_PARAM, 1e-3)
        vehicle.pos_ctrl = AutopilotPositionControl(
            own_position_controller(vehicle.pos_ctrl),
            clock=lambda: self.t_s,
            frozen=lambda: self.landed or not self.armed,
            k_i=lambda: self.params["SIM_Z_ACC_I"],
        )

    def custom_mode(self) -> int:
        raise NotImplementedError

    def decode_mode(self, base_mode: float, main: float, sub: float) -> str | None:
        """DO_SET_MODE / SET_MODE fields → a mode name, None if not one of ours."""
        raise NotImplementedError

    def split_custom_mode(self, base_mode: int, custom_mode: int) -> tuple[float, float, float]:
        """SET_MODE's (base_mode, custom_mode) as DO_SET_MODE's (base, main, sub)."""
        return float(base_mode), float(custom_mode), 0.0

    def entry_refusal(self, mode: str) -> str | None:
        """Flavour rules for entering ``mode`` (None = allowed)."""
        return None

    def flavour_prearm_failure(self) -> str | None:
        return None

    def attitude_thrust_n(self, sp: AttitudeSetpoint, q_d: np.ndarray) -> float:
        """The collective thrust [N] a SET_ATTITUDE_TARGET thrust means for this flavour."""
        return min(1.0, max(0.0, sp.thrust)) * self.v.af.max_thrust_n

    def flavour_guidance(self, kind: str) -> Command | None:
        """Guidance of flavour-specific kinds ('offboard', 'guided'); None → base handles it."""
        return None

    def fast_command(self, dt_s: float) -> Command | None:
        """An attitude-setpoint command flown this tick, or None to use :meth:`guidance`."""
        return None

    def flavour_failsafes(self) -> None:
        """Checked once per tick after the physics step."""

    def on_takeoff_command(self, param7: float) -> tuple[int, str | None]:
        raise NotImplementedError

    def on_takeoff_complete(self) -> None:
        """PX4 switches to HOLD, ArduPilot holds in GUIDED."""

    def takeoff_speed_m_s(self) -> float:
        return 1.5

    def land_speed_m_s(self) -> float:
        return 0.7

    def auto_disarm_delay_s(self) -> tuple[float, float]:
        """(after landing, armed without takeoff) delays [s]; <= 0 disables."""
        return (-1.0, -1.0)

    def on_setpoint(self) -> None:
        """Flavour hook on every valid offboard setpoint."""

    def on_mode_entered(self) -> None:
        """Flavour hook after a mode (re-)entry."""

    def on_landed(self) -> None:
        """Flavour hook on touchdown."""

    def on_param_changed(self, name: str) -> None:
        """Flavour hook after a PARAM_SET was stored."""

    # ----- small helpers ----------------------------------------------------------------
    @property
    def spec(self) -> ModeSpec:
        return self.MODES[self.mode]

    @property
    def landed(self) -> bool:
        return self.contact.landed

    def time_boot_ms(self) -> int:
        return telemetry.time_boot_ms(self.t_s)

    def send(self, msg) -> None:
        self._send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((self.t_s, severity, text))
        self.send(mav.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50]))

    def warn_once(self, key: str, severity: int, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.statustext(severity, text)

    def ack(self, command: int, result: int, requester: tuple[int, int] = (0, 0)) -> None:
        commands.ack(self, command, result, requester)

    def position_ok(self) -> bool:
        return self.v.estimator.valid

    def stream_recent(self, window_s: float = 1.0, min_count: int = 1, max_age_s: float = 0.5) -> bool:
        """A setpoint stream is live: ``min_count`` setpoints in ``window_s``, the last < ``max_age_s``.

        The default (one setpoint younger than 0.5 s, which a > 2 Hz stream always satisfies) is
        what PX4 checks in effect: MAVSDK sets one setpoint and calls ``offboard.start()`` at once
        (it re-sends at 20 Hz from then on), and PX4 accepts that.
        """
        if not self._sp_times or self.t_s - self._sp_times[-1] > max_age_s:
            return False
        return sum(1 for t in self._sp_times if self.t_s - t <= window_s) >= min_count

    def setpoint_age_s(self) -> float:
        return math.inf if not self._sp_times else self.t_s - self._sp_times[-1]

    def resolve_mode_name(self, name: str) -> str | None:
        n = str(name).strip().upper()
        n = self.ALIASES.get(n, n)
        return n if n in self.MODES else None

    # ----- arming -----------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        """Why arming would be refused now (None = armable)."""
        reason = prearm_failure(
            crashed=self.crashed, position_ok=self.position_ok(), landed=self.landed, tilt_deg=self.v.tilt_deg
        )
        return reason or self.flavour_prearm_failure()

    def arm(self, force: bool = False) -> tuple[bool, str | None]:
        if self.armed:
            return True, None
        reason = self.prearm_failure()
        if self.crashed or (reason and not force):
            return False, reason
        self.armed = True
        self._armed_at_s = self.t_s
        self.took_off = not self.landed
        self.home_enu_m = self.v.state.p_m.copy()
        self._enter_mode_state()
        self.statustext(SEV_INFO, "Armed by external command")
        self.send_home_position()
        return True, None

    def disarm(self, reason: str, force: bool = False) -> tuple[bool, str | None]:
        if not self.armed:
            return True, None
        if not (self.landed or force):
            return False, "not landed"
        self.armed = False
        self.statustext(SEV_INFO, f"Disarmed {reason}"[:50])
        return True, None

    def crash(self, why: str) -> None:
        if self.crashed:
            return
        self.crashed = True
        self.armed = False
        self.counters["failsafes"] += 1
        self.statustext(SEV_CRITICAL, f"Crash detected: {why}"[:50])

    # ----- modes ------------------------------------------------------------------------
    def set_mode(self, mode: str, source: str = "command") -> tuple[bool, str | None]:
        """Switch to ``mode`` (a name of :attr:`MODES`); returns (accepted, refusal reason)."""
        if mode not in self.MODES:
            return False, f"unknown mode {mode!r}"
        if self.MODES[mode].needs_position and not self.position_ok():
            return False, f"{mode} needs a position estimate"
        refusal = self.entry_refusal(mode)
        if refusal:
            return False, refusal
        if mode != self.mode:
            self.mode = mode
            self._enter_mode_state()
            self.statustext(SEV_INFO, f"Mode {mode} ({source})"[:50])
        return True, None

    def _enter_mode_state(self) -> None:
        """Capture the hold point and timers of the (re-)entered mode."""
        s = self.v.state
        p = self.v.estimator.p_m if self.position_ok() else s.p_m
        self._hold_p_m = np.array(p, dtype=float)
        self._hold_yaw_rad = yaw_enu_rad(s.q)
        self._mode_t0_s = self.t_s
        self._mode_z0_m = float(p[2])
        self._rate_ref.reset()
        self._guid_next_s = self.t_s
        self.on_mode_entered()

    # ----- what each mode flies (the laws: sim.autopilot.guidance) ---------------------
    def level_q(self) -> np.ndarray:
        return self.guide.level_q()

    def climb_rate_thrust_n(self, climb_m_s: float, q_d: np.ndarray) -> float:
        return self.guide.climb_rate_thrust_n(climb_m_s, q_d)

    def hold_command(self, p_d: np.ndarray, v_d: np.ndarray | None = None) -> Command:
        return self.guide.hold(p_d, self._hold_yaw_rad, v_d)

    def no_position_descent(self) -> Command:
        """Without a position estimate a position mode cannot hold: level and sink slowly."""
        self.warn_once("nopos-descent", SEV_CRITICAL, "No position estimate: descending level")
        return self.guide.level_descent()

    def guidance(self) -> Command:
        """Desired attitude and thrust [N] of the current mode; (None, 0) = motors idle."""
        kind = self.spec.kind
        out = self.flavour_guidance(kind)
        if out is not None:
            return out
        if kind == "manual":
            return IDLE if self.landed else self.guide.level_hold()
        if self.spec.needs_position and not self.position_ok():
            return IDLE if self.landed else self.no_position_descent()
        if kind == "position":
            return IDLE if self.landed else self.hold_command(self._hold_p_m)
        if kind == "takeoff":
            return self.takeoff_command()
        if kind == "land":
            return self.land_command()
        if kind == "rtl":
            return self.rtl_command()
        if kind == "offboard" and self.sp_kind == "position" and self.pos_sp is not None:
            return self.offboard_position_command()
        return IDLE

    def takeoff_command(self) -> Command:
        cmd, done = self.guide.takeoff(
            self._hold_p_m,
            self._mode_z0_m,
            self.home_enu_m[2] + self._takeoff_alt_m,
            self.t_s - self._mode_t0_s,
            self.takeoff_speed_m_s(),
            self._hold_yaw_rad,
        )
        if done:
            self.on_takeoff_complete()
        return cmd

    def land_command(self) -> Command:
        if self.landed:
            return IDLE
        if not self.position_ok():
            return self.no_position_descent()
        return self.guide.land(self.land_point_m(), self.land_speed_m_s(), self._hold_yaw_rad)

    def land_point_m(self) -> np.ndarray:
        """Where LAND puts the vehicle down [m, ENU, shape (3,); z unused]: the point at which it
        stops when it brakes from its velocity at mode entry at the horizontal acceleration
        bound of its position controller (k_t a_xy), found once per entry of the mode.

        Both real autopilots land a multicopter that has a position estimate at its braking stop
        point, not back where LAND began: PX4's Land mode projects the stop point from the
        velocity and its horizontal acceleration limit, ArduCopter's LAND starts its loiter
        target at the stopping point (docs/fault-tests.md)."""
        if self._land_point is None or self._land_point[0] != self._mode_t0_s:
            g = self.v.pos_ctrl.gains
            a_m_s2 = float(max(g.k_t[0], g.k_t[1])) * float(g.a_xy)
            p = stop_point_m(self._hold_p_m, self.v.estimator.v_m_s, a_m_s2)
            self._land_point = (self._mode_t0_s, p)
        return self._land_point[1]

    def rtl_command(self) -> Command:
        if self.landed and not self.armed:
            return IDLE
        if self.guide.over_home(self.home_enu_m):
            self.set_mode(self.LAND_MODE, "return: over home")
            return self.land_command()
        return self.guide.return_home(self.home_enu_m, self._mode_z0_m, self._hold_yaw_rad)

    def offboard_position_command(self) -> Command:
        """Eq. 5 on the estimate towards the last position/velocity target."""
        if not self.position_ok():
            return IDLE if self.landed else self.no_position_descent()
        sp = self.pos_sp
        est = self.v.estimator
        p_d = sp.p_d_m if sp.p_d_m is not None else est.p_m
        v_d = sp.v_d_m_s if sp.v_d_m_s is not None else np.zeros(3)
        yaw = self._hold_yaw_rad if sp.yaw_enu_rad is None else sp.yaw_enu_rad
        return self.guide.hold(p_d, yaw, v_d)

    def attitude_command(self, dt_s: float) -> Command:
        """The last attitude setpoint; body rates flown as an integrated reference attitude."""
        sp = self.sp
        q_d = sp.q_d
        if q_d is None:
            q_d = self._rate_ref.step(self.v.state.q, sp.omega_flu_rad_s, dt_s)
        return q_d, self.attitude_thrust_n(sp, q_d)

    # ----- per tick -----------------------------------------------------------------------
    def control(self, t_s: float, dt_s: float) -> Command:
        """What the inner loop flies during the next physics step (ENU/FLU q_d, thrust [N]),
        kept as :attr:`last_command` (what ATTITUDE_TARGET reports)."""
        cmd = self.last_command = self._control(t_s, dt_s)
        return cmd

    def _control(self, t_s: float, dt_s: float) -> Command:
        self.t_s = t_s
        self.v.estimator.update(t_s, self.v.state)
        if not self.armed or self.crashed:
            return IDLE
        # attitude targets are flown at physics rate; position guidance is decimated
        cmd = self.fast_command(dt_s)
        if cmd is None:
            if t_s >= self._guid_next_s:
                self._guid_next_s = t_s + 1.0 / GUIDANCE_HZ
                self._guid_cache = self.guidance()
            cmd = self._guid_cache
        q_d, thrust_n = cmd
        if q_d is None or self.v.plant is not None:
            # an autopilot's own inner loop puts tilt before yaw itself
            return cmd
        # tilt before yaw, as PX4 and ArduPilot do
        return limit_yaw_error(q_d, self.v.state.q, MAX_YAW_ERROR_RAD), thrust_n

    def after_step(self, t_s: float, dt_s: float) -> None:
        """Landing and crash detection, auto-disarm and failsafes after a physics step."""
        self.t_s = t_s
        info = self.v.last_info
        why = crash_reason(
            info, self.v.state, float(self.params.get("SIM_CRASH_SPD", DEFAULT_CRASH_SPEED_M_S))
        )
        if why:
            self.crash(why)
        if self.contact.update(info.on_ground, dt_s):
            self._landed_since_s = t_s
            self.on_landed()
        if not self.landed and self.armed:
            self.took_off = True
        if self.armed:
            after_land_s, preflight_s = self.auto_disarm_delay_s()
            reason = auto_disarm_reason(
                t_s=t_s,
                landed=self.landed,
                took_off=self.took_off,
                armed_at_s=self._armed_at_s,
                landed_since_s=self._landed_since_s,
                after_land_s=after_land_s,
                preflight_s=preflight_s,
            )
            if reason:
                self.disarm(reason)
                self.took_off = False
        self.flavour_failsafes()

    def landed_state(self) -> int:
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        kind = self.spec.kind
        if kind == "takeoff":
            return mav.MAV_LANDED_STATE_TAKEOFF
        if kind == "land":
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    # ----- telemetry (builders: sim.autopilot.telemetry) --------------------------------
    def emit_telemetry(self, t_s: float) -> None:
        for name in self.telemetry.due(t_s):
            msg = self.message_by_id(telemetry.STREAM_IDS[name])
            if msg is not None:
                self.send(msg)

    def message_by_id(self, msg_id: int):
        """The message ``msg_id`` as of now (a stream of ours or AUTOPILOT_VERSION), else None."""
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.msg_autopilot_version()
        name = telemetry.ID_TO_STREAM.get(msg_id)
        return getattr(self, "msg_" + name.lower())() if name else None

    def msg_heartbeat(self):
        return telemetry.heartbeat(
            self.MAV_AUTOPILOT, self.custom_mode(), armed=self.armed, crashed=self.crashed
        )

    def msg_sys_status(self):
        return telemetry.sys_status(
            vision=self.v.estimator.source == "vision",
            position_ok=self.position_ok(),
            prearm_ok=self.prearm_failure() is None,
            crashed=self.crashed,
        )

    def msg_extended_sys_state(self):
        return telemetry.extended_sys_state(self.landed_state())

    def msg_local_position_ned(self):
        est = self.v.estimator
        return telemetry.local_position_ned(self.t_s, est.p_m, est.v_m_s) if est.valid else None

    def _attitude_ned(self) -> tuple[list[float], list[float]]:
        """(q NED/FRD, body rates FRD [rad/s]) as the AHRS reports them this tick, sampled once
        for every message that carries them."""
        if self._att_cache_t_s != self.t_s:
            self._att_cache_t_s = self.t_s
            # plain floats: the same values as the array conversions, without NumPy's per-call cost
            q, omega = self.attitude_sensor.sample_floats(self.v.state.q, self.v.state.omega_rad_s)
            self._att_cache = (
                list(frames.attitude_enu_flu_to_ned_frd_wxyz(q)),
                list(frames.flu_to_frd_xyz(omega)),
            )
        return self._att_cache

    def msg_attitude_quaternion(self):
        return telemetry.attitude_quaternion(self.t_s, *self._attitude_ned())

    def msg_attitude(self):
        return telemetry.attitude(self.t_s, *self._attitude_ned())

    def msg_global_position_int(self):
        est = self.v.estimator
        if not est.valid:
            return None
        q_ned = self._attitude_ned()[0]
        return telemetry.global_position_int(
            self.t_s, self.home_lla, self.home_enu_m, est.p_m, est.v_m_s, q_ned
        )

    def msg_home_position(self):
        return telemetry.home_position(self.t_s, self.home_lla, self.home_enu_m)

    # the rest of PX4's onboard set (off unless configured or asked for)

    def msg_highres_imu(self):
        s = self.v.state
        af = self.v.af
        if self.v.on_ground:
            # resting on the ground: the support cancels gravity, the accelerometer reads +g up
            f = quat.rotate_inverse(s.q, np.array((0.0, 0.0, af.gravity_m_s2)))
        else:
            ext = self.v.ext_force_n
            f = quat.rotate_inverse(s.q, np.asarray(ext, dtype=float)) / af.mass_kg
            f[2] += self.v.thrust_n / af.mass_kg
        omega_frd = self._attitude_ned()[1]
        return telemetry.highres_imu(self.t_s, f, omega_frd, s.q, telemetry.alt_amsl_m(self.home_lla, s.p_m))

    def msg_odometry(self):
        est = self.v.estimator
        if not est.valid:
            return None
        q_ned, omega_frd = self._attitude_ned()
        return telemetry.odometry(self.t_s, est.p_m, est.v_m_s, self.v.state.q, q_ned, omega_frd)

    def msg_altitude(self):
        est = self.v.estimator
        p = est.p_m if est.valid else self.v.state.p_m
        return telemetry.altitude(self.t_s, self.home_lla, self.home_enu_m, p)

    def msg_attitude_target(self):
        q_d, thrust_n = self.last_command
        q_ned = self._attitude_ned()[0]
        if q_d is not None:
            q_ned = list(frames.attitude_enu_flu_to_ned_frd_wxyz(q_d))
        sp = self.sp
        rates = [0.0, 0.0, 0.0]
        if self.sp_kind == "attitude" and sp is not None and sp.omega_flu_rad_s is not None:
            rates = list(frames.flu_to_frd_xyz(sp.omega_flu_rad_s))
        return telemetry.attitude_target(self.t_s, q_ned, rates, thrust_n / self.v.af.max_thrust_n)

    def msg_position_target_local_ned(self):
        """Sent while a position target exists: an offboard position setpoint, or the hold
        point of an armed position mode; not otherwise (PX4 publishes none then)."""
        sp = self.pos_sp
        if self.spec.kind == "offboard" and self.sp_kind == "position" and sp is not None:
            yaw = self._hold_yaw_rad if sp.yaw_enu_rad is None else sp.yaw_enu_rad
            return telemetry.position_target_local_ned(self.t_s, sp.p_d_m, sp.v_d_m_s, yaw)
        if self.armed and self.spec.kind == "position":
            return telemetry.position_target_local_ned(self.t_s, self._hold_p_m, None, self._hold_yaw_rad)
        return None

    def motor_outputs(self) -> tuple[float, float, float, float] | None:
        """The four motor commands 0..1 (quad-X, PX4's order) from the thrust and torque flown
        during the last step; None while disarmed."""
        if not self.armed:
            return None
        af = self.v.af
        t = self.v.torque_nm
        tmax = af.max_torque_nm
        tau_frd = frames.flu_to_frd_xyz((t[0] / tmax[0], t[1] / tmax[1], t[2] / tmax[2]))
        return telemetry.motor_commands(self.v.thrust_n / af.max_thrust_n, tau_frd)

    def msg_servo_output_raw(self):
        return telemetry.servo_output_raw(self.t_s, self.motor_outputs())

    def msg_vfr_hud(self):
        est = self.v.estimator
        s = self.v.state
        p, v = (est.p_m, est.v_m_s) if est.valid else (s.p_m, s.v_m_s)
        yaw_ned = quat.to_euler_zyx(self._attitude_ned()[0])[2]
        throttle = self.v.thrust_n / self.v.af.max_thrust_n if self.armed else 0.0
        return telemetry.vfr_hud(p, v, yaw_ned, throttle, telemetry.alt_amsl_m(self.home_lla, p))

    def msg_wind_cov(self):
        return telemetry.wind_cov(self.t_s, telemetry.alt_amsl_m(self.home_lla, self.v.state.p_m))

    def msg_estimator_status(self):
        return telemetry.estimator_status(self.t_s, position_ok=self.position_ok())

    def msg_system_time(self):
        return telemetry.system_time(self.t_s, time.time())

    def msg_utm_global_position(self):
        est = self.v.estimator
        if not est.valid:
            return None
        return telemetry.utm_global_position(
            time.time(),
            self.sysid,
            self.home_lla,
            self.home_enu_m,
            est.p_m,
            est.v_m_s,
            airborne=not self.landed,
        )

    def msg_battery_status(self):
        return telemetry.battery_status()

    def send_home_position(self) -> None:
        self.send(self.msg_home_position())

    def msg_autopilot_version(self):
        return telemetry.autopilot_version(
            bytewise_params=self.BYTEWISE_PARAMS, flight_sw_version=self.FLIGHT_SW_VERSION, sysid=self.sysid
        )

    # ----- MAVLink input ----------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        ok = ts in (0, self.sysid) and tc in (0, 1)
        if not ok:
            self.counters["not_for_us"] += 1
        return ok

    def handle(self, msg, addr=None) -> None:
        """Dispatch one parsed MAVLink message (pymavlink object) from any client (:data:`HANDLERS`)."""
        name = HANDLERS.get(msg.get_type())
        if name is None:
            self.counters["unhandled"] += 1
            return
        getattr(self, name)(msg)

    def _rejected(self, r: Rejected) -> None:
        self.counters[r.counter] += 1
        self.warn_once(r.key, SEV_WARNING, r.text)

    def on_set_attitude_target(self, m) -> None:
        if not self._for_us(m):
            return
        sp = parse_attitude_target(m, self.t_s, self.sp.thrust if self.sp is not None else None)
        if isinstance(sp, Rejected):
            return self._rejected(sp)
        self.counters["setpoints"] += 1
        self._sp_times.append(self.t_s)
        self.sp = sp
        self.sp_kind = "attitude"
        self.on_setpoint()

    def on_set_position_target_local_ned(self, m) -> None:
        if not self._for_us(m):
            return
        sp = parse_position_target(m, self.t_s)
        if isinstance(sp, Rejected):
            return self._rejected(sp)
        self.counters["setpoints"] += 1
        self._sp_times.append(self.t_s)
        self.pos_sp = sp
        self.sp_kind = "position"
        self.on_setpoint()

    def _vision(self, p: np.ndarray | Rejected) -> None:
        if isinstance(p, Rejected):
            return self._rejected(p)
        self.counters["vision"] += 1
        if self.v.estimator.source == "vision":
            self.v.estimator.on_vision(self.t_s, p)

    def on_vision_position_estimate(self, m) -> None:
        self._vision(parse_vision(m.x, m.y, m.z))

    def on_odometry(self, m) -> None:
        self._vision(parse_odometry(m))

    def on_set_mode(self, m) -> None:
        if m.target_system not in (0, self.sysid):
            self.counters["not_for_us"] += 1
            return
        commands.on_set_mode_message(self, m)

    def on_command_long(self, m) -> None:
        if not self._for_us(m):
            return
        p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        commands.on_command(self, m.command, p, (m.get_srcSystem(), m.get_srcComponent()))

    def on_command_int(self, m) -> None:
        if not self._for_us(m):
            return
        p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
        commands.on_command(self, m.command, p, (m.get_srcSystem(), m.get_srcComponent()))

    # ----- parameters (protocol: sim.autopilot.param_protocol) --------------------------
    def on_param_request_list(self, m) -> None:
        if self._for_us(m):
            self.param_server.on_request_list(m)

    def on_param_request_read(self, m) -> None:
        if self._for_us(m):
            self.param_server.on_request_read(m)

    def on_param_set(self, m) -> None:
        if self._for_us(m):
            self.param_server.on_set(m)

    def _on_param_stored(self, name: str) -> None:
        self._configure_plant()
        self.on_param_changed(name)

    def _on_param_rejected(self, reason: str) -> None:
        self.counters["bad_fields"] += 1
        self.statustext(SEV_WARNING, reason[:50])

    def _configure_plant(self) -> None:
        """Hand the parameters to the vehicle's own inner loop, if it has one."""
        plant = self.v.plant
        if plant is not None:
            plant.configure(self.params, self.params.get(THRUST_CURVE_PARAM[plant.name]))

    # ----- external control (pilot takeover, world) ------------------------------------
    def status(self) -> dict:
        """A JSON-able snapshot for the status key and the console line."""
        s = self.v.state
        return {
            "sysid": self.sysid,
            "flavour": self.FLAVOUR,
            "mode": self.mode,
            "armed": self.armed,
            "landed": self.landed,
            "crashed": self.crashed,
            "estimate_ok": self.position_ok(),
            "p_enu_m": [round(float(x), 4) for x in s.p_m],
            "tilt_deg": round(self.v.tilt_deg, 2),
            "counters": dict(self.counters),
            "refuse": dict(self.refuse),
            "unsupported_commands": {str(k): v for k, v in self.unsupported_commands.items()},
        }
