"""One control tick, pure: given the fused state, the phase and the plan, the attitude setpoint.

No I/O, no clock of its own. The daemon's control thread calls :meth:`ControlStep.step` at the
control rate and sends what comes out. The math is the core's: eq. (5)
(:class:`~flightd.control.position.PositionController`), the attitude reference (eqs. 13–15) and
the thrust map; frames only through :mod:`flightd.geometry.frames`.

Phases (what the reference is):

- ``idle``: on the ground before take-off / after touchdown: level, idle thrust, current yaw.
- ``takeoff``: xy held where the take-off began, z ramped from the ground up to z_d at
  ``takeoff_rate_m_s`` (reference velocity = the ramp's rate), thrust from the controller.
- ``track``: the planner's ``p_d`` and ``v_d``, the yaw facing the target from the measured
  position (target locking, the plan's yaw is not used); a stale plan or a lost
  target becomes a hold at the position where it happened, facing the target's last position.
- ``hold``: a fixed point, zero reference velocity, facing the target's last position.
- ``land``: xy held, z ramped down at ``landing_rate_m_s`` to below the ground; once within
  ``ground_altitude_m`` of the ground, idle thrust (touchdown).

Every reference is clipped into the geofence. The total tilt of every setpoint (the angle
between body z and world z) is at most ``safety.max_tilt_deg`` for any state and reference:
the attitude points body z along eq. (5)'s force, which lies in a cylinder (horizontal at most
``m max(k_tx, k_ty) a_xy``, vertical at least ``m (g - k_tz a_z)``), and the gain check refuses
gains whose worst-case tilt, the cylinder's rim, reaches the bound. Thrust mapping
(``thrust_norm``):

- PX4, and ArduPilot with GUID_OPTIONS bit 3: ``|F_u| T_hover / (m g)`` (thrust is thrust).
- ArduPilot without bit 3: the thrust field is a climb rate, 0.5 = hold altitude, 1 / 0 = climb /
  sink at ``climb_rate_max_m_s``. The vertical channel then sends the climb rate eq. (5)'s
  inner loop asks for, ``v_z = v_dz - sat_bz(k_tz k_az e_z)``, as ``0.5 + 0.5 v_z / v_max``; the
  tilt still comes from F_u.

``T_hover`` is the configured ``vehicle.hover_thrust_norm`` or, with
``control.hover_thrust_estimator.enabled``, the online estimate
(:class:`~flightd.control.hover_thrust.HoverThrustEstimator`): eq. (5) has no integral and its
vertical correction is bounded, so a hover thrust off by more than about ``k_tz a_z / g`` could
never be held. The estimate starts from the configured value at each take-off and learns only
while airborne (above ``mission.ground_altitude_m``) in take-off, track, hold and land before
touchdown, from the thrust sent on the previous tick projected on world up and the tick-to-tick
change of the mocap vertical velocity, both through the same low-pass (``ACCEL_FILTER_HZ``).
While the vehicle is still on the ground in take-off and the reference ramp has left it more
than ``mission.ground_altitude_m`` behind, the estimate rises at ``liftoff_ramp_rate`` (per second)
(ground contact hides the thrust error the filter would learn from, and a hover thrust set too
low would otherwise never lift off). Not in climb-rate mode: there the thrust field is a rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightd.compiled import optional_extension, use_compiled
from flightd.config import VehicleConfig
from flightd.control.hover_thrust import HoverThrustEstimator, HoverThrustParams
from flightd.control.position import (
    STANDARD_GRAVITY_M_S2,
    PositionController,
    attitude_reference_wxyz,
    target_yaw_rad,
    thrust_norm,
)
from flightd.control.velocity import MAX_GAP_S as VELOCITY_MAX_GAP_S
from flightd.control.velocity import MIN_AXIS_Z as VELOCITY_MIN_AXIS_Z
from flightd.control.velocity import VelocityLagCompensator
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from flightd.vehicle.safety import Geofence

IDLE, TAKEOFF, TRACK, HOLD, LAND = "idle", "takeoff", "track", "hold", "land"

#: the interface and constant order this module hands the compiled law; another build is not used
LAW_C_API = 1
# the optional compiled law (setup.py); the Python step below is the reference
_law_c = optional_extension("flightd.control._law_c", LAW_C_API)
#: which implementations of the step this install has
LAWS = ("c", "python") if _law_c is not None else ("python",)
#: set to 1 to fly the pure Python step where the compiled one is built (comparisons, tests)
PURE_LAW_ENV = "FLIGHTD_PURE_LAW"

#: how far below the ground the landing reference goes, m (it must press the vehicle down)
LAND_BELOW_GROUND_M = 0.3
#: corner frequency of the low-pass on the differenced vertical velocity and on the thrust fed
#: to the hover-thrust estimate, Hz (differencing amplifies mocap noise)
ACCEL_FILTER_HZ = 5.0
#: a tick gap longer than this restarts the estimator's input filter, s
MAX_ESTIMATOR_GAP_S = 0.2


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What goes to the autopilot plus what it was computed from (for the state and the log).

    ``roll_deg``, ``pitch_deg``, ``yaw_deg``: NED/FRD Euler (the autopilot's convention).
    ``thrust_norm``: 0..1. ``reference_m``, ``velocity_ref_m_s``, ``force_n``: ENU float
    3-tuples (no arrays: one is made every tick); ``yaw_ref_rad``: ENU yaw.
    ``hover_thrust_norm``: the hover thrust the thrust was mapped with (configured or
    estimated, 0..1); ``hover_test_ratio``: the estimator's last innovation test ratio (> 1:
    rejected; 0 with the estimator off). Slots, not a ``__dict__``: one is made every tick
    (by the compiled law too, which fills the slots as ``__init__`` would).
    """

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    thrust_norm: float
    reference_m: tuple[float, float, float]
    velocity_ref_m_s: tuple[float, float, float]
    yaw_ref_rad: float
    force_n: tuple[float, float, float]
    note: str = ""
    hover_thrust_norm: float = 0.0
    hover_test_ratio: float = 0.0

    def finite(self) -> bool:
        return all(math.isfinite(x) for x in (self.roll_deg, self.pitch_deg, self.yaw_deg, self.thrust_norm))


@dataclass(frozen=True)
class Plan:
    """Planner output handed to the control thread. ``t_s``: monotonic time it was made.
    ``step_m``: (2,) ENU, the planner's step h* (``p_d = base + h*``), or None when not known."""

    p_d_m: np.ndarray
    v_d_m_s: np.ndarray
    yaw_rad: float
    t_s: float
    step_m: np.ndarray | None = None


def yaw_of(q) -> float:
    """ENU yaw of a FLU→ENU attitude ``[w, x, y, z]`` (array or tuple), rad."""
    return quat.to_euler_zyx(q)[2]


class ControlStep:
    """The per-tick control law of one vehicle (see module docstring)."""

    def __new__(cls, cfg: VehicleConfig, law: str = "auto"):
        if cls is ControlStep and _use_compiled(law):
            cls = _CompiledControlStep
        return super().__new__(cls)

    def __init__(self, cfg: VehicleConfig, law: str = "auto"):
        """``law``: ``"auto"`` (compiled where built and not ``FLIGHTD_PURE_LAW=1``), ``"c"``
        (ValueError where not built) or ``"python"``."""
        #: which implementation runs the step: "c" or "python"
        self.law = "python"
        self.cfg = cfg
        self.ctrl = PositionController(
            cfg.control.gains,
            cfg.mass_kg,
            max_thrust_n=cfg.max_thrust_n,
            max_tilt_deg=cfg.safety.max_tilt_deg,
        )
        self.fence = Geofence(cfg.safety.geofence_min_m, cfg.safety.geofence_max_m)
        self.climb_rate_mode = cfg.autopilot == "ardupilot" and not cfg.ardupilot.guid_options_thrust
        self.plan_timeout_s = 3.0 / cfg.planner.rate_hz + 0.1
        # The mocap velocity is low-passed (control.velocity_filter_tau_s); eq. 5 gets it without
        # the filter's lag, from the acceleration the measured attitude implies (control/velocity.py).
        self.velocity_comp = self._compensator(cfg.control.velocity_filter_tau_s)
        self.phase = IDLE
        self.phase_t0_s = 0.0
        self.anchor_m = np.zeros(3)  # takeoff/land/hold point
        self.ground_z_m = 0.0
        self.yaw_hold_rad = 0.0
        self.touchdown = False
        self._holding_in_track = False
        he = cfg.hover_thrust_estimator
        #: the online hover-thrust estimate (None: the configured hover thrust is used)
        self.hover_estimator: HoverThrustEstimator | None = None
        if he.enabled and not self.climb_rate_mode:
            self.hover_estimator = self._estimator(
                HoverThrustParams(
                    initial_norm=min(he.max_norm, max(he.min_norm, cfg.hover_thrust_norm)),
                    initial_std=he.initial_std_norm,
                    process_noise_std_per_s=he.process_noise_std,
                    accel_noise_std_m_s2=he.accel_noise_std_m_s2,
                    gate_sigma=he.gate_sigma,
                    min_norm=he.min_norm,
                    max_norm=he.max_norm,
                )
            )
        self._last_thrust_norm = 0.0  # what the previous tick sent (controller thrust only)
        self._est_t_s: float | None = None  # time of the previous estimator input
        self._est_vz_m_s = 0.0
        self._est_accel_m_s2 = 0.0  # low-passed vertical acceleration
        self._est_thrust_up = 0.0  # the thrust, through the same low-pass

    def _compensator(self, tau_s: float) -> VelocityLagCompensator:
        return VelocityLagCompensator(tau_s, STANDARD_GRAVITY_M_S2)

    def _estimator(self, params: HoverThrustParams) -> HoverThrustEstimator:
        return HoverThrustEstimator(params)

    @property
    def hover_thrust_norm(self) -> float:
        """The hover thrust the thrust map uses now (the estimate, or the configured value)."""
        est = self.hover_estimator
        return self.cfg.hover_thrust_norm if est is None else est.hover_thrust_norm

    # -- phase changes (called from the supervisor through the daemon) -------------------------

    def begin(self, phase: str, now_s: float, p_m, yaw_rad: float, ground_z_m: float | None = None):
        """Enter ``phase`` at ``now_s`` from position ``p_m`` (3,) ENU with heading ``yaw_rad``."""
        self.phase = phase
        self.phase_t0_s = now_s
        self.anchor_m = np.array(p_m, dtype=float)
        self.yaw_hold_rad = float(yaw_rad)
        self.touchdown = False
        self._holding_in_track = False
        if ground_z_m is not None:
            self.ground_z_m = float(ground_z_m)
        if phase == TAKEOFF and self.hover_estimator is not None:
            self.hover_estimator.reset()
        self._est_t_s = None

    # -- the tick -------------------------------------------------------------------------------

    def step(
        self,
        now_s: float,
        p_m,
        v_m_s,
        q,
        target_p_m=None,
        target_fresh: bool = False,
        plan: Plan | None = None,
    ) -> Setpoint:
        """One setpoint. ``p_m``, ``v_m_s`` (3,) ENU, ``q`` (4,) FLU→ENU attitude of self;
        ``target_p_m`` (3,) ENU last known target position (None = never seen). ``v_m_s`` is the
        low-passed mocap velocity; eq. 5 flies on it with the filter's lag removed
        (:class:`~flightd.control.velocity.VelocityLagCompensator`)."""
        # Plain floats from here on: woken cold at 100 Hz, every NumPy call costs the tick
        # several microseconds (flightd.geometry.quaternion).
        p = quat.as_floats(p_m)
        q = quat.as_floats(q)
        v = self.velocity_comp.update_xyz(now_s, v_m_s, q)
        yaw_now = yaw_of(q)
        face = yaw_now if target_p_m is None else target_yaw_rad(p, target_p_m, fallback_rad=yaw_now)
        zero = (0.0, 0.0, 0.0)
        c = self.cfg
        dt = max(0.0, now_s - self.phase_t0_s)
        note = ""

        if self.hover_estimator is not None:
            self._update_hover_estimate(now_s, p, v_m_s, q)
        if self.phase == IDLE:
            return self._idle(p, yaw_now)
        if self.phase == TAKEOFF:
            x0, y0, z0 = self.anchor_m.tolist()
            z1 = c.formation.altitude_m
            rate = c.control.takeoff_rate_m_s
            z = min(z1, z0 + rate * dt)
            p_d = (x0, y0, z)
            v_d = (0.0, 0.0, rate if z < z1 else 0.0)
            yaw = face
        elif self.phase == TRACK:
            fresh_plan = plan is not None and now_s - plan.t_s <= self.plan_timeout_s
            if fresh_plan and target_fresh:
                # Target locking from where the vehicle is: the plan's yaw faces the target from
                # p_d, and a vehicle held off its reference (a steady wind, a push) would then
                # look past the target by the angle its offset subtends.
                p_d, v_d, yaw = plan.p_d_m, plan.v_d_m_s, face
            else:
                # Hold where this started, facing where the target was last seen.
                if not self._holding_in_track:
                    self._holding_in_track = True
                    self.anchor_m = np.array([p[0], p[1], c.formation.altitude_m])
                p_d, v_d, yaw = self.anchor_m, zero, face
                note = "target lost: holding" if not target_fresh else "plan stale: holding"
            if fresh_plan and target_fresh:
                self._holding_in_track = False
        elif self.phase == HOLD:
            p_d, v_d, yaw = self.anchor_m, zero, face
        elif self.phase == LAND:
            x0, y0, z0 = self.anchor_m.tolist()
            z_floor = self.ground_z_m - LAND_BELOW_GROUND_M
            z = max(z_floor, z0 - c.control.landing_rate_m_s * dt)
            vz = -c.control.landing_rate_m_s if z > z_floor else 0.0
            if p[2] - self.ground_z_m < c.mission.ground_altitude_m:
                self.touchdown = True
            if self.touchdown:
                return self._idle(p, self.yaw_hold_rad, note="touchdown")
            p_d = (x0, y0, z)
            v_d = (0.0, 0.0, vz)
            yaw = self.yaw_hold_rad
        else:
            raise ValueError(f"unknown phase {self.phase!r}")
        return self._track(p, v, quat.as_floats(p_d), quat.as_floats(v_d), yaw, note)

    # -- pieces ---------------------------------------------------------------------------------

    def _update_hover_estimate(self, now_s: float, p, v_m_s, q) -> None:
        """Feed the estimator one tick (see module docstring); ``v_m_s`` the low-passed mocap
        velocity (before lag compensation: its own filter lag matches the thrust's below)."""
        est = self.hover_estimator
        c = self.cfg
        vz = float(v_m_s[2])
        t_prev = self._est_t_s
        self._est_t_s = now_s
        dt = 0.0 if t_prev is None else now_s - t_prev
        height = p[2] - self.ground_z_m
        airborne = height > c.mission.ground_altitude_m
        phase = self.phase
        flying = phase in (TAKEOFF, TRACK, HOLD) or (phase == LAND and not self.touchdown)
        if not (0.0 < dt <= MAX_ESTIMATOR_GAP_S) or not flying or self._last_thrust_norm <= 0.0:
            # (re)start the input filter at rest
            self._est_vz_m_s = vz
            self._est_accel_m_s2 = 0.0
            self._est_thrust_up = self._last_thrust_norm * quat.body_z_wxyz(q)[2]
            return
        thrust_up = self._last_thrust_norm * quat.body_z_wxyz(q)[2]
        accel = (vz - self._est_vz_m_s) / dt
        self._est_vz_m_s = vz
        k = dt / (dt + 1.0 / (2.0 * math.pi * ACCEL_FILTER_HZ))
        self._est_accel_m_s2 += k * (accel - self._est_accel_m_s2)
        self._est_thrust_up += k * (thrust_up - self._est_thrust_up)
        if airborne:
            est.update(self._est_thrust_up, self._est_accel_m_s2, dt)
        elif phase == TAKEOFF:
            ramp = c.hover_thrust_estimator.liftoff_ramp_rate
            ramp_s = now_s - self.phase_t0_s
            z_ref = min(c.formation.altitude_m, float(self.anchor_m[2]) + c.control.takeoff_rate_m_s * ramp_s)
            if ramp > 0.0 and z_ref - p[2] > c.mission.ground_altitude_m:
                hp = est.params
                est.hover_thrust_norm = min(hp.max_norm, est.hover_thrust_norm + ramp * dt)

    def _idle(self, p, yaw_enu_rad: float, note: str = "") -> Setpoint:
        roll, pitch, yaw_ned = frames.attitude_to_euler_ned_deg(quat.from_yaw_wxyz(yaw_enu_rad))
        thrust = 0.0 if self.climb_rate_mode else self.cfg.control.idle_thrust_norm
        self._last_thrust_norm = 0.0
        return Setpoint(
            roll,
            pitch,
            yaw_ned,
            thrust,
            p,
            (0.0, 0.0, 0.0),
            yaw_enu_rad,
            (0.0, 0.0, 0.0),
            note or "idle",
            self.hover_thrust_norm,
        )

    def _track(self, p, v, p_d, v_d, yaw_enu_rad: float, note: str) -> Setpoint:
        """``p``, ``v``, ``p_d``, ``v_d``: float 3-tuples, ENU."""
        p_dc = self.fence.clip_xyz(p_d)
        if p_dc != p_d:
            # do not keep pushing through the fence
            v_d = tuple(0.0 if a != b else w for a, b, w in zip(p_dc, p_d, v_d, strict=True))
            note = (note + "; " if note else "") + "reference clipped to geofence"
        f = self.ctrl.force_xyz(p, v, p_dc, v_d)
        hover = self.hover_thrust_norm  # read once: the thrust map and the record use the same
        roll, pitch, yaw_ned = frames.attitude_to_euler_ned_deg(attitude_reference_wxyz(f, yaw_enu_rad))
        if self.climb_rate_mode:
            g = self.ctrl.gains
            e_z = p[2] - p_dc[2]
            vz_cmd = v_d[2] - max(-g.b_z, min(g.b_z, float(g.k_t[2] * g.k_a[2]) * e_z))
            thrust = min(1.0, max(0.0, 0.5 + 0.5 * vz_cmd / self.cfg.ardupilot.climb_rate_max_m_s))
        else:
            thrust = thrust_norm(f, self.cfg.mass_kg, hover, STANDARD_GRAVITY_M_S2)
        self._last_thrust_norm = thrust
        est = self.hover_estimator
        return Setpoint(
            roll,
            pitch,
            yaw_ned,
            thrust,
            p_dc,
            v_d,
            yaw_enu_rad,
            f,
            note,
            hover,
            0.0 if est is None else est.test_ratio,
        )

    def takeoff_done(self, p_m) -> bool:
        """The ramp has reached z_d and the vehicle is within the take-off tolerance of it."""
        z1 = self.cfg.formation.altitude_m
        return abs(float(p_m[2]) - z1) <= self.cfg.mission.takeoff_tolerance_m


# -- the compiled law -------------------------------------------------------------------------

_PHASE_CODES = {IDLE: 0, TAKEOFF: 1, TRACK: 2, HOLD: 3, LAND: 4}


def _use_compiled(law: str) -> bool:
    return use_compiled(
        law,
        _law_c is not None,
        name="law",
        what="control law (flightd/control/_law_c.c)",
        pure_env=PURE_LAW_ENV,
    )


def _law_field(name: str, doc: str = "") -> property:
    """An attribute of the pure step's state kept in the compiled law's field ``name``."""
    return property(
        lambda self: getattr(self._law, name), lambda self, v: setattr(self._law, name, v), doc=doc
    )


def _law_optional(value: str, flag: str) -> property:
    """A float-or-None attribute kept as a float and a has-value flag in the compiled law."""

    def get(self):
        law = self._law
        return getattr(law, value) if getattr(law, flag) else None

    def put(self, v) -> None:
        law = self._law
        if v is None:
            setattr(law, flag, False)
        else:
            setattr(law, value, v)
            setattr(law, flag, True)

    return property(get, put)


class _LawCompensator(VelocityLagCompensator):
    """:class:`VelocityLagCompensator` whose state lives in the compiled law."""

    def __init__(self, law, tau_s: float, gravity_m_s2: float):
        self._law = law
        super().__init__(tau_s, gravity_m_s2)

    _t_s = _law_optional("comp_t", "comp_has_t")

    @property
    def _acc(self) -> tuple[float, float]:
        return (self._law.acc_x, self._law.acc_y)

    @_acc.setter
    def _acc(self, v) -> None:
        self._law.acc_x, self._law.acc_y = v


class _LawHoverEstimator(HoverThrustEstimator):
    """:class:`HoverThrustEstimator` whose state lives in the compiled law (its methods are
    the reference's, on that state)."""

    def __init__(self, law, params: HoverThrustParams):
        self._law = law
        super().__init__(params)

    hover_thrust_norm = _law_field("h", "the estimate (normalised thrust)")
    _var = _law_field("var")
    _accel_var = _law_field("accel_var")
    innovation_m_s2 = _law_field("innov")
    test_ratio = _law_field("ratio")
    accepted = _law_field("accepted")
    rejected = _law_field("rejected")


class _CompiledControlStep(ControlStep):
    """:class:`ControlStep` with ``step`` in ``flightd/control/_law_c.c``: every state the tick
    changes is a field of the compiled law, read and written here through properties, so the
    reference step (the fallback for inputs the compiled tick does not take) and every reader
    see the same state. ``anchor_m`` is an array built from the law when the law has moved it."""

    def __init__(self, cfg: VehicleConfig, law: str = "auto"):
        self._law = _law_c.Law()
        super().__init__(cfg, law)
        consts = self._law_constants()
        if consts is None:  # pragma: no cover - a configuration the compiled tick cannot mirror
            return
        self._law.configure(Setpoint, consts, self._pure_step)
        self.law = "c"
        # the instance attribute wins over the method: the caller's call is the C call
        self.step = self._law.tick

    def _pure_step(self, *args, **kwargs) -> Setpoint:
        return ControlStep.step(self, *args, **kwargs)

    def _compensator(self, tau_s: float) -> VelocityLagCompensator:
        return _LawCompensator(self._law, tau_s, STANDARD_GRAVITY_M_S2)

    def _estimator(self, params: HoverThrustParams) -> HoverThrustEstimator:
        return _LawHoverEstimator(self._law, params)

    def _law_constants(self) -> list[float] | None:
        """configure()'s constants in ``_law_c.c``'s order; None where the reference would
        raise on a constant itself (a zero divisor, an overflowing square), which only it
        then reproduces."""
        c = self.cfg
        ctrl = self.ctrl
        g = ctrl.gains
        ktka, ka, kb, kt = ctrl._gains_t
        est = self.hover_estimator
        try:
            if est is None:
                e = [0.0] * 9
            else:
                hp = est.params
                e = [
                    1.0,
                    hp.min_norm,
                    hp.max_norm,
                    hp.process_noise_std_per_s**2,
                    hp.gate_sigma**2,
                    hp.accel_noise_tau_s,
                    hp.min_thrust_up_norm,
                    hp.gravity_m_s2,
                    c.hover_thrust_estimator.liftoff_ramp_rate,
                ]
        except OverflowError:  # pragma: no cover - absurd estimator parameters
            return None
        climb_max = float(c.ardupilot.climb_rate_max_m_s)
        if self.climb_rate_mode and climb_max == 0.0:  # pragma: no cover - refused by the config
            return None
        vc = self.velocity_comp
        consts = [
            *ktka,
            *ka,
            *kb,
            *kt,
            g.b_xy,
            g.b_z,
            g.a_xy,
            g.a_z,
            ctrl.mass_kg,
            ctrl.gravity_m_s2,
            *self.fence._lo,
            *self.fence._hi,
            vc.tau_s,
            vc.g,
            VELOCITY_MAX_GAP_S,
            VELOCITY_MIN_AXIS_Z,
            1.0 if self.climb_rate_mode else 0.0,
            climb_max,
            c.control.idle_thrust_norm,
            c.hover_thrust_norm,
            *e,
            c.formation.altitude_m,
            c.control.takeoff_rate_m_s,
            c.control.landing_rate_m_s,
            c.mission.ground_altitude_m,
            self.plan_timeout_s,
            1.0 / (2.0 * math.pi * ACCEL_FILTER_HZ),
            MAX_ESTIMATOR_GAP_S,
            LAND_BELOW_GROUND_M,
        ]
        if len(consts) != _law_c.N_CONSTANTS:  # pragma: no cover - source and build disagree
            raise RuntimeError(f"compiled law wants {_law_c.N_CONSTANTS} constants, got {len(consts)}")
        return [float(x) for x in consts]

    @property
    def phase(self) -> str:
        return self._phase

    @phase.setter
    def phase(self, v: str) -> None:
        self._phase = v
        self._law.phase = _PHASE_CODES.get(v, -1)

    @property
    def anchor_m(self) -> np.ndarray:
        law = self._law
        if law.anchor_dirty:
            self._anchor = np.array([law.ax, law.ay, law.az])
            law.anchor_dirty = False
        return self._anchor

    @anchor_m.setter
    def anchor_m(self, v) -> None:
        law = self._law
        self._anchor = v
        law.anchor_dirty = False
        ok = isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (3,)
        if ok:
            law.ax, law.ay, law.az = v.tolist()
        law.anchor_ok = ok

    phase_t0_s = _law_field("t0")
    ground_z_m = _law_field("ground_z")
    yaw_hold_rad = _law_field("yaw_hold")
    touchdown = _law_field("touchdown")
    _holding_in_track = _law_field("holding")
    _last_thrust_norm = _law_field("last_thrust")
    _est_t_s = _law_optional("est_t", "est_has_t")
    _est_vz_m_s = _law_field("est_vz")
    _est_accel_m_s2 = _law_field("est_accel")
    _est_thrust_up = _law_field("est_thrust_up")
