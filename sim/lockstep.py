"""Lockstep closed-loop simulation of n vehicles surrounding a ground target. No I/O, no clock;
it runs wholly on the caller's thread.

Per vehicle, at the rates of the real system: the surround planner (eqs. 21-25, 20 Hz by
default, from ``PlannerParams.period_s``), the bounded position controller (eq. 5, 100 Hz) with
the attitude reference q_d = q_t ⊗ q_z (eqs. 13-15, 26-27), the bounded attitude controller
(eq. 16, 1 kHz) and the rigid-body dynamics (eq. 1, RK4 at 1 kHz). The position controller's
|F_u| [N] goes straight to the dynamics as collective thrust. The 1 kHz part runs vectorised
across vehicles (:mod:`sim.batch`); planner and position control use the reference
single-vehicle code. Every vehicle plans alone, from exact current positions of all vehicles
(no network delay in lockstep) and the target's pose.

World ENU, body FLU, metres, seconds, newtons, radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from flightd.control.attitude import AttitudeGains
from flightd.control.position import PositionController, PositionGains, attitude_reference
from flightd.geometry import quaternion as quat
from flightd.planning.surround import PlannerParams, SurroundPlanner
from sim.airframe import DEFAULT_AIRFRAME, Airframe
from sim.batch import (
    COMPILED_INNER,
    BatchAttitudeController,
    BatchDynamics,
    CompiledArduPilotPlant,
    CompiledInnerLoop,
    CompiledPx4Plant,
    ScalarInnerLoop,
)
from sim.disturbances import DisturbanceSchedule
from sim.target import StaticTarget


@dataclass
class LockstepConfig:
    """What to simulate.

    start_p_m: (n, 2|3) ENU start positions [m]; with 2 columns the vehicles start in the air
    at ``planner.altitude_m``; z = 0 starts them on the ground. start_yaw_rad: one value or n.
    vehicle_ids: ids passed to the planners (default 1..n). physics_hz / control_hz: rates of
    eqs. 1+16 and eq. 5 (planning rate = 1 / planner.period_s). record_hz: sampling of the
    result (must divide physics_hz).
    """

    start_p_m: np.ndarray
    duration_s: float
    planner: PlannerParams = field(default_factory=PlannerParams)
    target: object = field(default_factory=lambda: StaticTarget((0.0, 0.0, 0.0)))
    disturbances: DisturbanceSchedule = field(default_factory=DisturbanceSchedule)
    position_gains: PositionGains = field(default_factory=PositionGains)
    attitude_gains: AttitudeGains = field(default_factory=AttitudeGains)
    airframe: Airframe = DEFAULT_AIRFRAME
    start_yaw_rad: float | Sequence[float] = 0.0
    vehicle_ids: Sequence[int] | None = None
    physics_hz: float = 1000.0
    control_hz: float = 100.0
    record_hz: float = 100.0
    ground_z_m: float = 0.0
    feed_target_velocity: bool = True  # give the planners the target's velocity (feed-forward)
    feed_own_velocity: bool = True  # give each planner its vehicle's velocity (collision lookahead)
    # Yaw priority: the heading sent to eq. 16 stays within this of the current heading (None:
    # off). Eq. 16 tracks the full quaternion error; with a large yaw error the tilt is carried
    # round with the yaw and the thrust points the wrong way, so a vehicle starting far off its
    # heading flies away (benchmarks/RESULTS.md). PX4 and ArduPilot prioritise tilt over yaw.
    max_yaw_error_rad: float | None = 0.5
    # 1 kHz inner loop: "compiled" (sim/_inner_c.c, every vehicle over the steps between two
    # events in one call), "vector" (sim.batch NumPy classes, arrays (13, n)), "scalar" (plain
    # Python floats per vehicle, the reference); "auto": compiled when built, else scalar up to
    # 4 vehicles and vector above. All compute the same (tests: tests/test_lockstep_formation.py).
    # "px4" / "ardupilot": not eq. 16 but PX4's / ArduCopter's own inner loop, mixer, lagging
    # motors and rotor drag of the airframe (sim.inner.px4 / sim.inner.ardupilot, sim.plant;
    # compiled only, sim.batch.CompiledPx4Plant / CompiledArduPilotPlant), flown with the
    # collective thrust |F_u| / max_thrust_n; torque_nm then records the motors' torque.
    inner_loop: str = "auto"
    px4_params: dict | None = None  # PX4 parameters of the "px4" inner loop (defaults: PX4's)
    ardupilot_params: dict | None = None  # ArduPilot parameters of "ardupilot" (defaults: Copter's)


@dataclass
class LockstepResult:
    """Recorded run, sampled at ``record_hz`` (T samples, n vehicles). All ENU / FLU.

    t_s (T,); p_m, v_m_s (T, n, 3); q (T, n, 4) FLU→ENU; omega_rad_s (T, n, 3) body;
    p_d_m, v_d_m_s (T, n, 3) planner references; yaw_d_rad (T, n); force_n (T, n, 3) F_u of eq. 5;
    thrust_n (T, n) = |F_u|; torque_nm (T, n, 3) eq. 16 before saturation; omega_step_m (T, n)
    ω_i of eq. 23 in m/step; cost (T, n) Λ_i(h*); target_p_m, target_v_m_s (T, 3); vehicle_ids (n,).
    Planner and controller outputs are held between their updates.
    """

    t_s: np.ndarray
    p_m: np.ndarray
    v_m_s: np.ndarray
    q: np.ndarray
    omega_rad_s: np.ndarray
    p_d_m: np.ndarray
    v_d_m_s: np.ndarray
    yaw_d_rad: np.ndarray
    force_n: np.ndarray
    thrust_n: np.ndarray
    torque_nm: np.ndarray
    omega_step_m: np.ndarray
    cost: np.ndarray
    target_p_m: np.ndarray
    target_v_m_s: np.ndarray
    vehicle_ids: np.ndarray
    planner: PlannerParams

    # ---- derived quantities used by tests and benchmarks -------------------------------
    def rel_xy_m(self) -> np.ndarray:
        """(T, n, 2) horizontal position relative to the target."""
        return self.p_m[:, :, :2] - self.target_p_m[:, None, :2]

    def target_distance_m(self) -> np.ndarray:
        """(T, n) horizontal distance to the target [m]."""
        r = self.rel_xy_m()
        return np.hypot(r[..., 0], r[..., 1])

    def bearing_rad(self) -> np.ndarray:
        """(T, n) bearing of each vehicle seen from the target, unwrapped in time [rad]."""
        r = self.rel_xy_m()
        return np.unwrap(np.arctan2(r[..., 1], r[..., 0]), axis=0)

    def yaw_rad(self) -> np.ndarray:
        """(T, n) ENU heading of body x [rad]."""
        w, x, y, z = (self.q[..., k] for k in range(4))
        return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def facing_error_rad(self) -> np.ndarray:
        """(T, n) angle between body x (horizontal) and the direction to the target [rad]."""
        r = self.rel_xy_m()
        to_target = np.arctan2(-r[..., 1], -r[..., 0])
        return np.abs((self.yaw_rad() - to_target + np.pi) % (2 * np.pi) - np.pi)

    def pair_distances_m(self, horizontal: bool = True) -> np.ndarray:
        """(T, n, n) distances between vehicles [m] (diagonal = inf)."""
        p = self.p_m[:, :, :2] if horizontal else self.p_m
        d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
        n = d.shape[1]
        d[:, np.arange(n), np.arange(n)] = np.inf
        return d

    def min_separation_m(self, horizontal: bool = True) -> np.ndarray:
        """(T,) smallest distance between any two vehicles [m]."""
        return self.pair_distances_m(horizontal).min(axis=(1, 2))

    def angular_gaps_rad(self) -> np.ndarray:
        """(T, n) gaps between consecutive vehicles in angular order around the target [rad]."""
        r = self.rel_xy_m()
        a = np.sort(np.mod(np.arctan2(r[..., 1], r[..., 0]), 2 * np.pi), axis=1)
        return np.diff(np.concatenate([a, a[:, :1] + 2 * np.pi], axis=1), axis=1)

    def circling_rate_rad_s(self, t0_s: float, t1_s: float) -> np.ndarray:
        """(n,) mean angular speed around the target over [t0_s, t1_s] [rad/s]."""
        i0 = int(np.searchsorted(self.t_s, t0_s))
        i1 = int(np.searchsorted(self.t_s, t1_s)) - 1
        b = self.bearing_rad()
        return (b[i1] - b[i0]) / (self.t_s[i1] - self.t_s[i0])

    def window(self, t0_s: float, t1_s: float = math.inf) -> slice:
        """Index slice of samples with t0_s <= t < t1_s."""
        return slice(int(np.searchsorted(self.t_s, t0_s)), int(np.searchsorted(self.t_s, t1_s)))


def _ratio(a_hz: float, b_hz: float, what: str) -> int:
    r = a_hz / b_hz
    k = round(r)
    if k < 1 or abs(r - k) > 1e-9:
        raise ValueError(f"{what}: {a_hz:g} Hz is not a whole multiple of {b_hz:g} Hz")
    return k


def run_lockstep(cfg: LockstepConfig) -> LockstepResult:
    """Simulate ``cfg`` and return the recorded arrays."""
    prm = cfg.planner
    af = cfg.airframe
    start = np.asarray(cfg.start_p_m, dtype=float)
    if start.ndim != 2 or start.shape[1] not in (2, 3) or start.shape[0] < 1:
        raise ValueError(f"start_p_m must have shape (n, 2) or (n, 3), got {start.shape}")
    if not np.all(np.isfinite(start)):
        raise ValueError("start_p_m is not finite")
    if not (math.isfinite(cfg.duration_s) and cfg.duration_s > 0):
        raise ValueError(f"duration_s must be positive (got {cfg.duration_s})")
    n = start.shape[0]
    if start.shape[1] == 2:
        start = np.column_stack([start, np.full(n, prm.altitude_m)])
    ids = list(range(1, n + 1)) if cfg.vehicle_ids is None else [int(v) for v in cfg.vehicle_ids]
    if len(ids) != n or len(set(ids)) != n:
        raise ValueError(f"vehicle_ids must be {n} distinct integers (got {cfg.vehicle_ids!r})")
    yaw0 = np.broadcast_to(np.asarray(cfg.start_yaw_rad, dtype=float), (n,))

    dt = 1.0 / cfg.physics_hz
    ctrl_every = _ratio(cfg.physics_hz, cfg.control_hz, "control_hz")
    plan_every = _ratio(cfg.physics_hz, 1.0 / prm.period_s, "planner period_s")
    rec_every = _ratio(cfg.physics_hz, cfg.record_hz, "record_hz")
    steps = round(cfg.duration_s * cfg.physics_hz)

    if cfg.inner_loop not in ("auto", "compiled", "vector", "scalar", "px4", "ardupilot"):
        raise ValueError(
            "inner_loop must be 'auto', 'compiled', 'vector', 'scalar', 'px4' or 'ardupilot' "
            f"(got {cfg.inner_loop!r})"
        )
    if cfg.inner_loop in ("compiled", "px4", "ardupilot") and not COMPILED_INNER:
        raise ValueError(
            f"inner_loop {cfg.inner_loop!r}: the compiled inner step is not built in this install"
        )
    own = cfg.inner_loop in ("px4", "ardupilot")  # an autopilot's own loop: thrust as a fraction
    compiled = own or cfg.inner_loop == "compiled" or (cfg.inner_loop == "auto" and COMPILED_INNER)
    scalar = not compiled and (cfg.inner_loop == "scalar" or (cfg.inner_loop == "auto" and n <= 4))
    planners = [SurroundPlanner(prm, vid) for vid in ids]
    pos_ctrl = PositionController(cfg.position_gains, af.mass_kg, gravity_m_s2=af.gravity_m_s2)
    if cfg.inner_loop == "px4":
        inner_c = CompiledPx4Plant(af, n, cfg.px4_params, cfg.ground_z_m)
        att = inner_c
    elif cfg.inner_loop == "ardupilot":
        inner_c = CompiledArduPilotPlant(af, n, cfg.ardupilot_params, cfg.ground_z_m)
        att = inner_c
    elif compiled:
        inner_c = CompiledInnerLoop(cfg.attitude_gains, af, n, cfg.ground_z_m)
        att = inner_c
    elif scalar:
        inner = ScalarInnerLoop(cfg.attitude_gains, af, n, cfg.ground_z_m)
        att = inner
    else:
        att = BatchAttitudeController(cfg.attitude_gains, af.inertia_kg_m2, n)
        dyn = BatchDynamics(af, n, cfg.ground_z_m)

    if own:
        x = inner_c.x[:, :13].T  # (13, n) view of the compiled plant's rigid-body state
    elif compiled:
        x = inner_c.xs.T  # (13, n) view of the compiled loop's state
    else:
        x = dyn.x if not scalar else np.zeros((13, n))
    x[0:3] = start.T
    if own:
        inner_c.x[:, inner_c.ground_column] = start[:, 2] <= cfg.ground_z_m  # starting on the ground
    for i in range(n):
        x[6:10, i] = quat.from_yaw(float(yaw0[i]))

    p_d = start.copy()
    p_d[:, 2] = prm.altitude_m
    v_d = np.zeros((n, 3))
    yaw_d = yaw0.copy()
    omega_step = np.zeros(n)
    cost = np.zeros(n)
    force = np.zeros((n, 3))
    force[:, 2] = af.mass_kg * af.gravity_m_s2
    thrust = np.linalg.norm(force, axis=1)
    q_d = np.zeros((4, n))

    n_rec = steps // rec_every + 1
    rec = {
        "t_s": np.zeros(n_rec),
        "p_m": np.zeros((n_rec, n, 3)),
        "v_m_s": np.zeros((n_rec, n, 3)),
        "q": np.zeros((n_rec, n, 4)),
        "omega_rad_s": np.zeros((n_rec, n, 3)),
        "p_d_m": np.zeros((n_rec, n, 3)),
        "v_d_m_s": np.zeros((n_rec, n, 3)),
        "yaw_d_rad": np.zeros((n_rec, n)),
        "force_n": np.zeros((n_rec, n, 3)),
        "thrust_n": np.zeros((n_rec, n)),
        "torque_nm": np.zeros((n_rec, n, 3)),
        "omega_step_m": np.zeros((n_rec, n)),
        "cost": np.zeros((n_rec, n)),
        "target_p_m": np.zeros((n_rec, 3)),
        "target_v_m_s": np.zeros((n_rec, 3)),
    }
    dist = cfg.disturbances
    gust_times = dist.gust_changes_s() if dist else []
    ext = None
    next_gust = 0
    target = cfg.target
    tp, tv, _ = target.pose_at(0.0)
    r_i = 0
    tau = np.zeros((3, n))
    max_yaw_err = cfg.max_yaw_error_rad

    cols: list[list[float]] = x.T.tolist()  # the scalar inner loop's state (per vehicle)
    thrust_l = thrust.tolist()
    tau_l = [(0.0, 0.0, 0.0)] * n
    ext_l = None
    # compiled: the physics steps where something else happens (a tick, a push, a gust change);
    # the inner loop runs through the steps between them in one call
    event_steps = _event_steps(steps, (plan_every, ctrl_every, rec_every), dist, gust_times, dt)
    next_event = 0
    k = -1
    while k < steps:
        k += 1
        t = k * dt
        due = k % plan_every == 0 or k % ctrl_every == 0 or k % rec_every == 0
        if scalar and due:
            x[...] = np.array(cols).T
            tau = np.array(tau_l).T
        if k % plan_every == 0 or k % ctrl_every == 0:
            tp, tv, _ = target.pose_at(t)
        if k % plan_every == 0 and k < steps:
            pos_xy = x[0:2].T.tolist()  # plain floats: the planner reads them one by one
            tv_in = tv if cfg.feed_target_velocity else None
            vel_xy = x[3:5].T.tolist() if cfg.feed_own_velocity else None
            for i in range(n):
                peers = {ids[j]: pos_xy[j] for j in range(n) if j != i}
                own_v = vel_xy[i] if vel_xy is not None else None
                out = planners[i].plan(pos_xy[i], tp, peers, target_v_m_s=tv_in, own_v_m_s=own_v)
                p_d[i] = out.p_d_m
                v_d[i] = out.v_d_m_s
                yaw_d[i] = out.yaw_rad
                omega_step[i] = out.omega_step_m
                cost[i] = out.cost
        if k % ctrl_every == 0 and k < steps:
            for i in range(n):
                f = pos_ctrl.force(x[0:3, i], x[3:6, i], p_d[i], v_d[i])
                force[i] = f
                thrust[i] = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
                yaw_cmd = yaw_d[i]
                if max_yaw_err is not None:
                    w, qx, qy, qz = x[6:10, i]
                    yaw_now = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                    err = (yaw_cmd - yaw_now + math.pi) % (2.0 * math.pi) - math.pi
                    yaw_cmd = yaw_now + max(-max_yaw_err, min(max_yaw_err, err))
                q_d[:, i] = attitude_reference(f, yaw_cmd)
            att.set_reference(q_d)
            thrust_l = thrust.tolist()
        if k % rec_every == 0:
            rec["t_s"][r_i] = t
            rec["p_m"][r_i] = x[0:3].T
            rec["v_m_s"][r_i] = x[3:6].T
            rec["q"][r_i] = x[6:10].T
            rec["omega_rad_s"][r_i] = x[10:13].T
            rec["p_d_m"][r_i] = p_d
            rec["v_d_m_s"][r_i] = v_d
            rec["yaw_d_rad"][r_i] = yaw_d
            rec["force_n"][r_i] = force
            rec["thrust_n"][r_i] = thrust
            rec["torque_nm"][r_i] = tau.T
            rec["omega_step_m"][r_i] = omega_step
            rec["cost"][r_i] = cost
            rec["target_p_m"][r_i] = tp
            rec["target_v_m_s"][r_i] = tv
            r_i += 1
        if k == steps:
            break
        if dist:
            for push in dist.pushes_between(t, t + dt):
                if push.vehicle_id in ids:
                    i = ids.index(push.vehicle_id)
                    disp = np.zeros(3) if push.displacement_m is None else push.displacement_m.copy()
                    if push.towards_vehicle_id in ids:
                        j = ids.index(push.towards_vehicle_id)
                        # the scalar loop's cols are current; x is synced only on control ticks
                        pi, pj = (cols[i][:3], cols[j][:3]) if scalar else (x[0:3, i], x[0:3, j])
                        disp += push.displacement_towards(pi, pj)
                    if disp.any():
                        x[0:3, i] += disp
                        for c3 in range(3):
                            cols[i][c3] += float(disp[c3])
                    if push.impulse_n_s is not None:
                        x[3:6, i] += push.impulse_n_s / af.mass_kg
                        for c3 in range(3):
                            cols[i][3 + c3] += float(push.impulse_n_s[c3]) / af.mass_kg
            while next_gust < len(gust_times) and gust_times[next_gust] <= t:
                next_gust += 1
                g = dist.gust_force_n(t, ids)
                ext = g.T.copy() if np.any(g) else None
                ext_l = g.tolist() if np.any(g) else None
        if compiled:
            while event_steps[next_event] <= k:
                next_event += 1
            run_to = event_steps[next_event]
            inner_c.ext[...] = 0.0 if ext is None else ext.T
            inner_c.run(thrust / af.max_thrust_n if own else thrust, run_to - k, dt)
            tau = inner_c.tau.T
            k = run_to - 1
        elif scalar:
            torque, rk4 = inner.torque, inner.rk4
            for i, s in enumerate(cols):
                tq = torque(i, s[6:10], s[10:13])
                tau_l[i] = tq
                rk4(s, thrust_l[i], tq, dt, ext_l[i] if ext_l is not None else (0.0, 0.0, 0.0))
        else:
            tau = att.torque(x[6:10], x[10:13])
            dyn.step(x, thrust, tau, dt, ext)

    return LockstepResult(vehicle_ids=np.array(ids), planner=prm, **rec)


def _event_steps(steps: int, every: Sequence[int], dist, gust_times: Sequence[float], dt: float) -> list[int]:
    """Sorted physics-step indices at which the loop must stop (ticks, pushes, gust changes),
    ending with ``steps``. Pushes and gusts use the same tests as the loop (``t <= push < t + dt``,
    ``change <= t`` with ``t = k dt``)."""
    out = {steps}
    for e in every:
        out.update(range(0, steps, e))
    if dist:
        for push in dist.pushes:
            k = max(0, int(push.t_s / dt) - 2)
            while k < steps and not (k * dt <= push.t_s < k * dt + dt):
                if k * dt > push.t_s:
                    break
                k += 1
            if k < steps and k * dt <= push.t_s < k * dt + dt:
                out.add(k)
        for g in gust_times:
            k = max(0, int(g / dt) - 2)
            while k < steps and not g <= k * dt:
                k += 1
            out.add(min(k, steps))
    return sorted(out)
