"""One simulated quadrotor: rigid body (eq. 1), its inner loop at physics rate (the paper's
bounded attitude controller, eq. 16, with instant thrust; or an autopilot's own inner loop with
mixer, motors and drag, :mod:`sim.plant`), and the vehicle's own state estimate (truth or fused
vision).

The autopilot model (:mod:`sim.autopilot`) decides *what* to fly each tick — a desired
attitude ``q_d`` (ENU/FLU, ``[w, x, y, z]``) and a collective thrust in newtons, or motors off;
this module flies it. World ENU, body FLU, SI units throughout. No I/O.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from flightd.control.attitude import AttitudeController, AttitudeGains
from flightd.control.position import PositionController, PositionGains
from flightd.geometry import quaternion as quat
from sim.airframe import Airframe
from sim.dynamics import RigidBodyState, StepInfo, step
from sim.plant import COMPILED_PLANT, CompiledPlant, InnerLoopPlant

#: vision older than this makes the position estimate invalid [s]
VISION_TIMEOUT_S = 0.5
#: time constant of the vision correction of the position [s]
VISION_TAU_S = 0.05
#: an innovation longer than this resets the estimate onto the sample [m]
VISION_RESET_M = 0.5
#: longest EKF vision delay the estimate's truth history covers [s]
MAX_VISION_DELAY_S = 0.3


def tilt_rad(q: np.ndarray) -> float:
    """Angle between body z and world z [rad] for attitude ``q`` (0 level, π upside down)."""
    _w, x, y, _ = q
    c = 1.0 - 2.0 * (x * x + y * y)
    return math.acos(max(-1.0, min(1.0, c)))


def yaw_enu_rad(q: np.ndarray) -> float:
    """ENU heading of body x [rad] (Z-Y-X yaw of the ENU/FLU attitude)."""
    return quat.to_euler_zyx(q)[2]


class Estimator:
    """The autopilot's position/velocity estimate, ENU, updated once per physics step.

    ``source='truth'``: the simulated truth (a perfect GPS/INS).

    ``source='vision'``: an external-vision navigation filter as on a mocap rig. Between vision
    samples the estimate is propagated from an ideal IMU: it moves exactly as the truth does, so
    it is the truth plus a position error ``e_p`` that only the vision changes, and its velocity
    is the truth's. Each vision position (VISION_POSITION_ESTIMATE, ODOMETRY, [m, ENU]) is
    fused at its arrival time minus the EKF's vision delay (:attr:`delay_s`: PX4
    EKF2_EV_DELAY, ArduPilot VISO_DELAY_MS): the innovation is taken against the estimate at
    that past time (a truth history plus ``e_p``) and ``e_p`` moves by α = 1 − exp(−T/τ) of it
    (sample interval T, τ = :data:`VISION_TAU_S`). The first sample, the first after
    :data:`VISION_TIMEOUT_S` without one, and a sample whose innovation exceeds
    :data:`VISION_RESET_M` reset the estimate onto it (an EKF rejects such a jump, then resets
    onto the vision). No vision for VISION_TIMEOUT_S = no estimate.
    Attitude always comes from the simulated AHRS (truth).
    """

    def __init__(self, source: str, delay_s: float = 0.0):
        if source not in ("truth", "vision"):
            raise ValueError(f"estimate source must be 'truth' or 'vision', got {source!r}")
        self.source = source
        self.p_m = np.zeros(3)
        self.v_m_s = np.zeros(3)
        self.valid = source == "truth"
        self.delay_s = float(delay_s)
        self._delay_param: tuple[dict, str, float] | None = None
        self._vis_t_s: float | None = None
        self._e_p = [0.0, 0.0, 0.0]
        self._t_s = 0.0
        #: (t_s, x, y, z) of the truth at each update, newest last
        self._hist: deque[tuple[float, float, float, float]] = deque(maxlen=4096)
        self.vision_samples = 0
        self.last_innovation_m = (0.0, 0.0, 0.0)

    def bind_delay(self, params: dict, name: str, scale: float) -> None:
        """Read the vision delay from ``params[name] * scale`` [s] at each sample (the
        autopilot's parameter table, so a PARAM_SET takes effect at once)."""
        self._delay_param = (params, name, float(scale))

    def _delay(self) -> float:
        if self._delay_param is not None:
            params, name, scale = self._delay_param
            self.delay_s = float(params.get(name, 0.0)) * scale
        return min(MAX_VISION_DELAY_S, max(0.0, self.delay_s))

    def _truth_at(self, t_s: float) -> tuple[float, float, float] | None:
        """The truth position at (the last update at or before) ``t_s``; None if not kept."""
        for t, x, y, z in reversed(self._hist):
            if t <= t_s + 1e-9:
                return x, y, z
        return None

    def on_vision(self, t_s: float, p_enu_m: np.ndarray) -> None:
        """A vision position [m, ENU] arrived at sim time ``t_s`` (an update at ``t_s`` came first)."""
        self.vision_samples += 1
        if self.source != "vision":
            return
        z = [float(p_enu_m[0]), float(p_enu_m[1]), float(p_enu_m[2])]
        last = self._vis_t_s
        if last is not None and t_s < last:
            return
        now = self._t_s
        t_m = min(now, t_s) - self._delay()
        truth = self._truth_at(t_m)
        if truth is None:
            truth = self._truth_at(now)
            t_m = now
        if truth is None:
            return
        self._vis_t_s = t_s
        ep = self._e_p
        y = [z[i] - (truth[i] + ep[i]) for i in range(3)]
        self.last_innovation_m = (y[0], y[1], y[2])
        if last is None or t_s - last > VISION_TIMEOUT_S or math.hypot(*y) > VISION_RESET_M:
            # reset onto the sample: the estimate at t_m is z
            for i in range(3):
                ep[i] = z[i] - truth[i]
            return
        alpha = 1.0 - math.exp(-min(0.2, max(1e-3, t_s - last)) / VISION_TAU_S)
        for i in range(3):
            ep[i] += alpha * y[i]

    def vision_age_s(self, t_s: float) -> float:
        return math.inf if self._vis_t_s is None else t_s - self._vis_t_s

    def update(self, t_s: float, truth: RigidBodyState) -> None:
        if self.source == "truth":
            # the truth arrays themselves (read-only use): no copies at physics rate
            self.p_m = truth.p_m
            self.v_m_s = truth.v_m_s
            self.valid = True
            return
        self._t_s = t_s
        p, v = truth.p_m, truth.v_m_s
        px, py, pz = float(p[0]), float(p[1]), float(p[2])
        h = self._hist
        while h and h[-1][0] >= t_s:
            h.pop()
        h.append((t_s, px, py, pz))
        while h[0][0] < t_s - MAX_VISION_DELAY_S - 0.05:
            h.popleft()
        self.valid = self.vision_age_s(t_s) <= VISION_TIMEOUT_S
        if self.valid:
            ep = self._e_p
            self.p_m = np.array((px + ep[0], py + ep[1], pz + ep[2]))
            self.v_m_s = v.copy()


class SimVehicle:
    """Physics, inner loop and estimate of one vehicle.

    ``start_p_m`` (3,) ENU; ``yaw_enu_rad`` heading; ``roll_rad`` an initial roll (to start a
    vehicle tilted on the ground). The position controller (eq. 5, default gains) is available to
    the autopilot for its own position modes as :attr:`pos_ctrl`.

    ``compiled``: step an own inner loop's plant with :class:`sim.plant.CompiledPlant` (True:
    required; None, the default: where the extension is built) or with the reference
    :class:`sim.plant.InnerLoopPlant` (False). The state arrays are then views into the
    compiled plant's state.
    """

    def __init__(
        self,
        airframe: Airframe,
        start_p_m,
        yaw_enu_rad: float = math.pi / 2,
        roll_rad: float = 0.0,
        estimate: str = "truth",
        attitude_gains: AttitudeGains | None = None,
        position_gains: PositionGains | None = None,
        inner_loop: str = "paper",
        compiled: bool | None = None,
    ):
        self.af = airframe
        self.inner_loop = inner_loop
        #: the realistic plant (inner loop, mixer, motors, drag); None for the paper's eq. 16
        self.plant = None if inner_loop == "paper" else InnerLoopPlant(airframe, inner_loop)
        q0 = quat.multiply(quat.from_yaw(yaw_enu_rad), quat.from_axis_angle(np.array([1.0, 0, 0]), roll_rad))
        self.state = RigidBodyState(p_m=np.array(start_p_m, dtype=float), q=quat.normalize(q0))
        #: the compiled step of :attr:`plant` (None: the reference steps it)
        self.compiled_plant: CompiledPlant | None = None
        if self.plant is not None and (compiled or (compiled is None and COMPILED_PLANT)):
            cp = self.compiled_plant = CompiledPlant(self.plant)
            x = cp.x
            x[:13] = self.state.as_vector()
            self.state = RigidBodyState(p_m=x[0:3], v_m_s=x[3:6], q=x[6:10], omega_rad_s=x[10:13])
        self.att_ctrl = AttitudeController(attitude_gains or AttitudeGains(), airframe.inertia_kg_m2)
        self.pos_ctrl = PositionController(
            position_gains or PositionGains(),
            airframe.mass_kg,
            gravity_m_s2=airframe.gravity_m_s2,
            max_thrust_n=airframe.max_thrust_n,
        )
        self.estimator = Estimator(estimate)
        self.estimator.update(0.0, self.state)
        self.ext_force_n = np.zeros(3)
        self.on_ground = self.state.p_m[2] <= 1e-9
        self.last_info = StepInfo(on_ground=self.on_ground)
        self.thrust_n = 0.0
        self.torque_nm = np.zeros(3)

    @property
    def tilt_deg(self) -> float:
        return math.degrees(tilt_rad(self.state.q))

    def step(self, dt_s: float, q_d: np.ndarray | None, thrust_n: float) -> StepInfo:
        """Advance the physics by ``dt_s``: the inner loop tracks ``q_d`` with ``thrust_n`` (the
        nominal thrust [N]: command × the airframe's max thrust); ``q_d=None`` means motors off.
        External force :attr:`ext_force_n` [N, ENU] acts while airborne."""
        s = self.state
        f = self.ext_force_n
        if self.plant is not None:
            return self._plant_step(dt_s, q_d, thrust_n)
        if (
            q_d is None
            and self.on_ground
            and s.p_m[2] <= 0.0
            and not (f[0] or f[1] or f[2])
            and not (any(s.v_m_s.tolist()) or any(s.omega_rad_s.tolist()))
        ):
            # motors off, resting on the ground, nothing pushing: the state cannot change
            self.thrust_n = 0.0
            self.last_info = StepInfo(on_ground=True)
            return self.last_info
        if q_d is None:
            thrust_n = 0.0
            torque = np.zeros(3)
        else:
            torque = self.att_ctrl.torque(s.q, s.omega_rad_s, q_d)
        self.thrust_n = thrust_n
        self.torque_nm = torque
        info = step(s, thrust_n, torque, dt_s, self.af)
        if not info.on_ground and (f[0] != 0.0 or f[1] != 0.0 or f[2] != 0.0):
            # operator splitting: the rigid-body step knows only thrust and torque
            s.v_m_s += f * (dt_s / self.af.mass_kg)
        self.on_ground = info.on_ground
        self.last_info = info
        return info

    def _plant_step(self, dt_s: float, q_d, thrust_n: float) -> StepInfo:
        s = self.state
        f = self.ext_force_n
        cp = self.compiled_plant
        if (
            q_d is None
            and self.on_ground
            and s.p_m[2] <= 0.0
            and not (f[0] or f[1] or f[2])
            and not (any(s.v_m_s.tolist()) or any(s.omega_rad_s.tolist()))
            and not (cp.spinning() if cp is not None else self.plant.motors.spinning())
        ):
            self.thrust_n = 0.0
            self.last_info = StepInfo(on_ground=True)
            return self.last_info
        if cp is not None:
            if type(f) is not np.ndarray or f.dtype != np.float64:
                f = np.asarray(f, dtype=float)
            on_g, touchdown, speed, thrust, tx, ty, tz = cp.step(
                q_d, thrust_n / self.af.max_thrust_n, dt_s, f, self.on_ground
            )
            self.thrust_n = thrust
            self.torque_nm = np.array((tx, ty, tz))
            info = StepInfo(on_ground=on_g != 0.0, touchdown_speed_m_s=speed, touchdown=touchdown != 0.0)
            self.on_ground = info.on_ground
            self.last_info = info
            return info
        ext = (0.0, 0.0, 0.0) if self.on_ground else (float(f[0]), float(f[1]), float(f[2]))
        info = self.plant.step(s, q_d, thrust_n / self.af.max_thrust_n, dt_s, ext, self.on_ground)
        self.thrust_n = self.plant.thrust_n
        self.torque_nm = np.array(self.plant.torque_nm)
        self.on_ground = info.on_ground
        self.last_info = info
        return info

    def push(self, displacement_m=None, impulse_n_s=None) -> None:
        """A scripted or commanded push: move by ``displacement_m`` (3,) ENU and/or add
        ``impulse_n_s / m`` to the velocity. The vehicle never goes below the ground."""
        s = self.state
        if displacement_m is not None:
            d = np.asarray(displacement_m, dtype=float)
            if d.shape == (3,) and np.all(np.isfinite(d)):
                s.p_m += d
                s.p_m[2] = max(0.0, s.p_m[2])
        if impulse_n_s is not None:
            j = np.asarray(impulse_n_s, dtype=float)
            if j.shape == (3,) and np.all(np.isfinite(j)):
                s.v_m_s += j / self.af.mass_kg


def _bind_states(x: np.ndarray, vehicles) -> None:
    """Copy each vehicle's state into column k of the batch state ``x`` (13, n) and make its
    ``state`` views into that column, so the batch steps it in place."""
    for k, v in enumerate(vehicles):
        x[:, k] = v.state.as_vector()
        v.state = RigidBodyState(p_m=x[0:3, k], v_m_s=x[3:6, k], q=x[6:10, k], omega_rad_s=x[10:13, k])


def _airframe_key(af: Airframe) -> tuple:
    return (af.mass_kg, tuple(af.inertia_kg_m2), af.max_thrust_n, tuple(af.max_torque_nm), af.gravity_m_s2)


def _gains_key(g: AttitudeGains) -> tuple:
    return (tuple(g.k_r), tuple(g.k_c), tuple(g.k_d), g.c_xy, g.c_z, g.d_xy, g.d_z)


class BatchPhysics:
    """Steps several :class:`SimVehicle` of one airframe together with :mod:`sim.batch`
    (vectorised eq. 1 RK4 and eq. 16, checked against the scalar reference by their tests).

    The vehicles' :class:`RigidBodyState` arrays become views into the batch state, so
    everything that reads or pushes ``vehicle.state`` keeps working unchanged.
    """

    def __init__(self, vehicles: list[SimVehicle]):
        from sim.batch import BatchAttitudeController, BatchDynamics

        if not vehicles:
            raise ValueError("BatchPhysics needs at least one vehicle")
        af = vehicles[0].af
        key = _airframe_key(af)
        gains = vehicles[0].att_ctrl.gains
        for v in vehicles:
            if _airframe_key(v.af) != key or _gains_key(v.att_ctrl.gains) != _gains_key(gains):
                raise ValueError("BatchPhysics needs one airframe and one set of attitude gains")
        n = len(vehicles)
        self.vehicles = vehicles
        self.dyn = BatchDynamics(af, n)
        self.att = BatchAttitudeController(gains, af.inertia_kg_m2, n)
        x = self.dyn.x
        _bind_states(x, vehicles)
        self._q_d = np.zeros((4, n))
        self._q_d[0] = 1.0
        self._thrust = np.zeros(n)
        self._on = np.zeros(n, dtype=bool)
        self._ext = np.zeros((3, n))

    def step(self, dt_s: float, commands: list[tuple[np.ndarray | None, float]]) -> None:
        """One step of every vehicle; ``commands[k] = (q_d or None for motors off, thrust_n)``."""
        q_d, thrust, on = self._q_d, self._thrust, self._on
        for k, (q, t) in enumerate(commands):
            if q is None:
                on[k] = False
                thrust[k] = 0.0
            else:
                on[k] = True
                q_d[:, k] = q
                thrust[k] = t
        x = self.dyn.x
        self.att.set_reference(q_d)
        tau = self.att.torque(x[6:10], x[10:13])
        if not on.all():
            tau[:, ~on] = 0.0
        ext = None
        for k, v in enumerate(self.vehicles):
            f = v.ext_force_n
            if f[0] != 0.0 or f[1] != 0.0 or f[2] != 0.0:
                if ext is None:
                    ext = self._ext
                    ext[:] = 0.0
                ext[:, k] = f
        on_ground, touchdown, speed = self.dyn.step(x, thrust, tau, dt_s, ext)
        for k, v in enumerate(self.vehicles):
            info = StepInfo(bool(on_ground[k]), float(speed[k]), bool(touchdown[k]))
            v.last_info = info
            v.on_ground = info.on_ground
            v.thrust_n = float(thrust[k])


def plant_key(af: Airframe, inner_loop: str) -> tuple:
    """Vehicles with equal keys can share one :class:`BatchPlantPhysics` (the whole airframe,
    actuator fields included, and the inner loop)."""
    return (
        *_airframe_key(af),
        af.motor_time_constant_s,
        af.thrust_curve_fac,
        tuple(af.rotor_drag_n_s_m),
        af.thrust_scale,
        af.thrust_sag_per_min,
        inner_loop,
    )


class BatchPlantPhysics:
    """Steps several :class:`SimVehicle` with an own inner loop (one airframe, one inner loop)
    together with :class:`sim.batch_plant.BatchPlant`: :meth:`SimVehicle.step` for each of them,
    vectorised. As in :class:`BatchPhysics` the vehicles' state arrays become views into the
    batch state."""

    def __init__(self, vehicles: list[SimVehicle]):
        from sim.batch_plant import BatchPlant

        if not vehicles:
            raise ValueError("BatchPlantPhysics needs at least one vehicle")
        if any(v.plant is None for v in vehicles):
            raise ValueError("BatchPlantPhysics needs vehicles with an own inner loop")
        key = plant_key(vehicles[0].af, vehicles[0].inner_loop)
        if any(plant_key(v.af, v.inner_loop) != key for v in vehicles):
            raise ValueError("BatchPlantPhysics needs one airframe and one inner loop")
        n = len(vehicles)
        self.vehicles = vehicles
        self.plant = BatchPlant(vehicles[0].af, [v.plant for v in vehicles])
        x = self.plant.x
        _bind_states(x, vehicles)
        self._q_d = np.zeros((4, n))
        self._q_d[0] = 1.0
        self._thrust = np.zeros(n)
        self._on = np.zeros(n, dtype=bool)
        self._ground = np.zeros(n, dtype=bool)
        self._ext = np.zeros((3, n))
        self._max_thrust_n = vehicles[0].af.max_thrust_n

    def step(self, dt_s: float, commands: list[tuple[np.ndarray | None, float]]) -> None:
        """One step of every vehicle; ``commands[k] = (q_d or None for motors off, thrust_n)``."""
        q_d, thrust, on, ground = self._q_d, self._thrust, self._on, self._ground
        ext = None
        for k, (q, t) in enumerate(commands):
            v = self.vehicles[k]
            ground[k] = v.on_ground
            if q is None:
                on[k] = False
                thrust[k] = 0.0
            else:
                on[k] = True
                q_d[:, k] = q
                thrust[k] = t
            f = v.ext_force_n
            if f[0] != 0.0 or f[1] != 0.0 or f[2] != 0.0:
                if ext is None:
                    ext = self._ext
                    ext[:] = 0.0
                ext[:, k] = f
        pl = self.plant
        on_ground, touchdown, speed = pl.step(q_d, on, thrust / self._max_thrust_n, dt_s, ext, ground)
        thrust_n = pl.thrust_n.tolist()
        tau = pl.torque_nm  # a new array every step: the views below stay valid
        for k, v in enumerate(self.vehicles):
            info = StepInfo(bool(on_ground[k]), float(speed[k]), bool(touchdown[k]))
            v.last_info = info
            v.on_ground = info.on_ground
            v.thrust_n = thrust_n[k]
            v.torque_nm = tau[:, k]
