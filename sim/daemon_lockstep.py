"""flightd's own control tick and planner in lockstep with the simulated vehicles. No network,
no clock; one thread.

:func:`run_mission` flies a scenario (:mod:`sim.scenario.scenario`) the way ``flightd sim``
does, but without processes, Zenoh or MAVLink, as fast as the CPU allows: per vehicle the
daemon's :class:`~flightd.vehicle.control_step.ControlStep` (eq. 5, the attitude reference, the
thrust map with the hover-thrust estimate) at ``control.rate_hz``, its planner step
(:meth:`~flightd.vehicle.planner_loop.PlannerLoop.plan_once`) at ``planner.rate_hz``, its mocap
tracks (:class:`~flightd.vehicle.state.MocapTrack`, the velocity filter) fed by a mocap model
with the scenario's latency, noise and drops, and the simulator's
:class:`~sim.vehicle.SimVehicle` with the scenario's inner loop (the paper's eq. 16, or PX4's /
ArduPilot's own with motors and drag, :mod:`sim.plant`) at the physics rate. The configs are the
ones ``flightd sim`` generates (:func:`sim.scenario.runner.write_configs`), loaded by their own
loaders, so a scenario means the same thing in both.

Simplified against the full stack: the mission sequence is idle (warm-up) → take-off → track
(each vehicle on its own, once its take-off is done) → land after ``duration_s`` with every
vehicle tracking; no MAVLink link, no autopilot mode logic (the setpoint is flown as PX4's
offboard attitude mode flies it: thrust × max thrust, yaw error limited on the paper path);
peers' positions are exact and current (no state-message delay); the own pose is not forwarded
to an autopilot estimator. Failures the daemon would act on end a vehicle's flight: take-off
timeout (ramp + 30 s), leaving the geofence, a crash.

World ENU, body FLU, SI units.
"""

from __future__ import annotations

import heapq
import math
import tempfile
from dataclasses import dataclass, field, replace

import numpy as np

from flightd.config import load_vehicle_config
from flightd.control.attitude import limit_yaw_error
from flightd.geometry import frames
from flightd.vehicle import control_step as cs
from flightd.vehicle import mission as ms
from flightd.vehicle.planner_loop import PlannerLoop, make_planner
from flightd.vehicle.state import MocapTrack
from sim.autopilot.base import MAX_YAW_ERROR_RAD
from sim.config import load_config
from sim.disturbances import disturbances_from_config
from sim.scenario import metrics as mx
from sim.scenario.scenario import Scenario
from sim.target import target_from_config
from sim.vehicle import SimVehicle

#: take-off longer than the ramp plus this fails the vehicle (as the supervisor's timeout)
TAKEOFF_EXTRA_S = 30.0
#: warm-up on the ground at idle thrust before the take-off, s
WARMUP_S = 1.2
#: truth sampling for the metrics, Hz
RECORD_HZ = 50.0


@dataclass
class VehicleOutcome:
    """One vehicle's run: ``failure`` ("" = none), take-off duration, hover-thrust estimate at
    the end (None when off), sent-setpoint tilt violations."""

    vehicle_id: int
    failure: str = ""
    takeoff_s: float | None = None
    hover_thrust_norm: float | None = None
    tilt_violations: int = 0


@dataclass
class MissionResult:
    """``metrics``: :func:`sim.scenario.metrics.compute_metrics` plus ``failures`` of the
    vehicles; ``t_s`` (T,), ``p_m`` {id: (T, 3)} truth, ``z_ref_m`` {id: (T,)} the reference
    altitude, ``hover_norm`` {id: (T,)} the thrust map's hover thrust."""

    metrics: dict
    vehicles: list[VehicleOutcome]
    t_s: np.ndarray
    p_m: dict[int, np.ndarray]
    z_ref_m: dict[int, np.ndarray]
    hover_norm: dict[int, np.ndarray]
    phases: dict[int, list[str]] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return bool(self.metrics["passed"])


class _Peers:
    """The peer table the planner step reads: the other vehicles' exact current positions."""

    def __init__(self):
        self.positions: dict[int, np.ndarray] = {}

    def active(self, now):
        return dict(self.positions)

    def avoided(self, now):
        return {}

    def refresh(self, now):
        return []


class _ControlPort:
    """What the planner step reads from the control loop: the two tracks; takes the plan,
    re-stamped with simulated time (the planner stamps it with the wall clock)."""

    def __init__(self, velocity_tau_s: float):
        self.self_track = MocapTrack(velocity_tau_s)
        self.target_track = MocapTrack(velocity_tau_s)
        self.plan: cs.Plan | None = None
        self.now_s = 0.0

    def set_plan(self, plan: cs.Plan) -> None:
        self.plan = replace(plan, t_s=self.now_s)


class _Vehicle:
    def __init__(self, vid, cfg, sim_vcfg):
        self.vid = vid
        self.cfg = cfg
        self.sim = SimVehicle(
            sim_vcfg.airframe,
            sim_vcfg.start_enu_m,
            yaw_enu_rad=math.radians(sim_vcfg.yaw_enu_deg),
            inner_loop=sim_vcfg.inner_loop,
        )
        self.step = cs.ControlStep(cfg)
        self.port = _ControlPort(cfg.control.velocity_filter_tau_s)
        self.peers = _Peers()
        self.phase = "warmup"
        self.mission_state = ms.WARMUP
        planner, leash = make_planner(cfg)
        self.planner = PlannerLoop(
            cfg,
            planner=planner,
            leash=leash,
            control=self.port,
            peers=self.peers,
            mission_state=lambda: self.mission_state,
            error=lambda why: None,
            log_record=lambda topic, rec: None,
        )
        self.q_d = None
        self.thrust_n = 0.0
        self.out = VehicleOutcome(vid)
        self.t_phase_s = 0.0
        self.ground_z_m = float(sim_vcfg.start_enu_m[2])


def _write_configs(sc: Scenario, out_dir: str):
    from sim.scenario.runner import Ports, write_configs

    n = len(sc.vehicles)
    # never bound: the configs only need well-formed, distinct ports
    ports = Ports(
        47000,
        47001,
        list(range(47002, 47002 + n)),
        list(range(47100, 47100 + n)),
        list(range(47200, 47200 + n)),
    )
    return write_configs(sc, out_dir, ports)


def run_mission(
    sc: Scenario,
    *,
    daemon_overrides: dict | None = None,
    duration_s: float | None = None,
    physics_hz: float | None = None,
    max_time_s: float = 400.0,
) -> MissionResult:
    """Fly scenario ``sc`` in lockstep; ``daemon_overrides``: keys merged into every vehicle's
    ``vehicle`` section of the generated flightd config (e.g. a mis-set ``hover_thrust_norm``,
    or the airframe an integrator calibrated: ``mass_kg``, ``max_thrust_n``) and, under the key
    ``"control"``, into its ``control`` section. ``duration_s``: time in formation (default: the
    scenario's). ``max_time_s``: simulated time after which the run is cut."""
    import yaml

    with tempfile.TemporaryDirectory(prefix="flightd-lockstep-") as tmp:
        files = _write_configs(sc, tmp)
        if daemon_overrides:
            for path in files.vehicle_yamls:
                with open(path, encoding="utf-8") as fh:
                    doc = yaml.safe_load(fh)
                over = dict(daemon_overrides)
                ctl = over.pop("control", None)
                doc["vehicle"].update(over)
                if ctl:
                    doc.setdefault("control", {}).update(ctl)
                with open(path, "w", encoding="utf-8") as fh:
                    yaml.safe_dump(doc, fh)
        sim_cfg = load_config(files.sim_yaml)
        cfgs = [load_vehicle_config(p) for p in files.vehicle_yamls]
    return _fly(
        sc, sim_cfg, cfgs, duration_s if duration_s is not None else sc.duration_s, physics_hz, max_time_s
    )


def _fly(sc, sim_cfg, cfgs, duration_s, physics_hz, max_time_s) -> MissionResult:
    rng = np.random.default_rng(sim_cfg.seed)
    veh = [_Vehicle(c.vehicle_id, c, sv) for c, sv in zip(cfgs, sim_cfg.vehicles, strict=True)]
    ids = [v.vid for v in veh]
    target = target_from_config(sim_cfg.target)
    dist = disturbances_from_config(sim_cfg.disturbances)
    gust_times = dist.gust_changes_s()
    mc = sim_cfg.mocap
    dt = 1.0 / (physics_hz or sim_cfg.physics_hz)
    c0 = cfgs[0]
    ctrl_every = max(1, round(1.0 / (c0.control.rate_hz * dt)))
    plan_every = max(1, round(1.0 / (c0.planner.rate_hz * dt)))
    mocap_every = max(1, round(1.0 / (mc.rate_hz * dt)))
    rec_every = max(1, round(1.0 / (RECORD_HZ * dt)))
    queue: list = []  # (deliver_s, seq, vehicle index or -1 target, stamp, p, q)
    seq = 0
    rec_t, rec_p, rec_q, rec_tp, rec_zr, rec_h = (
        [],
        {i: [] for i in ids},
        {i: [] for i in ids},
        [],
        {i: [] for i in ids},
        {i: [] for i in ids},
    )
    t_all_track = None
    t_land = None
    ramp_s = c0.formation.altitude_m / c0.control.takeoff_rate_m_s
    next_gust = 0
    k = 0
    while True:
        t = k * dt
        if t > max_time_s:
            break
        tp, _tv, _ = target.pose_at(t)
        # mocap: sample, then deliver what the latency lets through
        if k % mocap_every == 0:
            bodies = [(i, v.sim.state.p_m, v.sim.state.q) for i, v in enumerate(veh)]
            bodies.append((-1, np.asarray(tp, dtype=float), np.array([1.0, 0.0, 0.0, 0.0])))
            for i, p, q in bodies:
                if mc.drop_fraction > 0 and rng.random() < mc.drop_fraction:
                    continue
                pm = (
                    p + rng.normal(0.0, mc.position_noise_std_m, 3)
                    if mc.position_noise_std_m > 0
                    else p.copy()
                )
                heapq.heappush(
                    queue, (t + mc.latency_s, seq, i, t, tuple(pm.tolist()), tuple(np.asarray(q).tolist()))
                )
                seq += 1
        while queue and queue[0][0] <= t + 1e-12:
            _, _, i, stamp, p, q = heapq.heappop(queue)
            for v in veh:
                if i == -1:
                    v.port.target_track.update(stamp, p, q, t)
                elif v is veh[i]:
                    v.port.self_track.update(stamp, p, q, t)
        if k % plan_every == 0:
            for v in veh:
                v.port.now_s = t
                v.peers.positions = {
                    u.vid: np.array(u.port.self_track.snapshot[0])
                    for u in veh
                    if u is not v and u.port.self_track.snapshot
                }
                if v.mission_state == ms.TRACK:
                    v.planner.plan_once(t)
        if k % ctrl_every == 0:
            for v in veh:
                _control_tick(v, t, ramp_s)
            tracking = [v.mission_state == ms.TRACK for v in veh if not v.out.failure]
            if t_all_track is None and veh and all(v.mission_state == ms.TRACK for v in veh):
                t_all_track = t
            if t_all_track is not None and t_land is None and t >= t_all_track + duration_s:
                t_land = t
                for v in veh:
                    if v.mission_state == ms.TRACK:
                        _begin(v, t, cs.LAND, ms.LAND)
            if (
                t_all_track is None
                and not any(tracking)
                and all(v.out.failure or v.mission_state == ms.TRACK for v in veh)
            ):
                break  # every vehicle failed before tracking
            if t_land is not None and all(v.mission_state in ("landed", "failed") for v in veh):
                break
        if k % rec_every == 0:
            rec_t.append(t)
            rec_tp.append(np.asarray(tp, dtype=float))
            for v in veh:
                rec_p[v.vid].append(v.sim.state.p_m.copy())
                rec_q[v.vid].append(v.sim.state.q.copy())
                sp = v.step
                rec_zr[v.vid].append(c0.formation.altitude_m if v.mission_state == ms.TRACK else math.nan)
                rec_h[v.vid].append(sp.hover_thrust_norm)
        # disturbances
        # [k dt, (k + 1) dt): the next step's start exactly, so no push falls in two steps
        for push in dist.pushes_between(t, (k + 1) * dt):
            if push.vehicle_id in ids:
                i = ids.index(push.vehicle_id)
                disp = np.zeros(3) if push.displacement_m is None else push.displacement_m.copy()
                if push.towards_vehicle_id in ids:
                    j = ids.index(push.towards_vehicle_id)
                    disp += push.displacement_towards(veh[i].sim.state.p_m, veh[j].sim.state.p_m)
                veh[i].sim.push(disp if disp.any() else None, push.impulse_n_s)
        while next_gust < len(gust_times) and gust_times[next_gust] <= t:
            next_gust += 1
            g = dist.gust_force_n(t, ids)
            for i, v in enumerate(veh):
                v.sim.ext_force_n = np.array(g[i], dtype=float)
        for v in veh:
            info = v.sim.step(dt, v.q_d, v.thrust_n)
            if info.touchdown and info.touchdown_speed_m_s > 3.0 and not v.out.failure:
                _fail(v, f"crash at {info.touchdown_speed_m_s:.1f} m/s")
        k += 1

    t_arr = np.array(rec_t)
    traj = mx.Trajectories(
        t_arr, {i: np.array(rec_p[i]) for i in ids}, {i: np.array(rec_q[i]) for i in ids}, np.array(rec_tp)
    )
    f0 = c0.formation
    spec = mx.FormationSpec(
        f0.target_distance_m, f0.signed_circling_rate_rad_s, c0.planner.safety_distance_m, f0.altitude_m
    )
    start = (t_all_track if t_all_track is not None else t) + sc.start_after_track_s
    window = mx.Window(start, t_land if t_land is not None else t)
    m = mx.compute_metrics(
        traj,
        spec,
        sc.criteria,
        window=window,
        scenario=sc.name,
        control_bound_violations=sum(v.out.tilt_violations for v in veh),
        extra={"mode": "lockstep"},
    )
    fails = [f"uav{v.vid}: {v.out.failure}" for v in veh if v.out.failure]
    if t_all_track is None and not fails:
        fails.append("the formation was never up (time limit)")
    if fails:
        m["failures"] = fails + m["failures"]
        m["passed"] = False
    for v in veh:
        est = v.step.hover_estimator
        v.out.hover_thrust_norm = None if est is None else est.hover_thrust_norm
    return MissionResult(
        m,
        [v.out for v in veh],
        t_arr,
        traj.positions_m,
        {i: np.array(rec_zr[i]) for i in ids},
        {i: np.array(rec_h[i]) for i in ids},
    )


def _begin(v: _Vehicle, t: float, phase: str, state: str) -> None:
    p = v.port.self_track.snapshot
    pos = v.sim.state.p_m if p is None else p[0]
    q = v.sim.state.q if p is None else p[1]
    v.step.begin(
        phase, t, pos, cs.yaw_of(q), v.ground_z_m if phase in (cs.TAKEOFF, cs.LAND, cs.IDLE) else None
    )
    v.mission_state = state
    v.t_phase_s = t


def _fail(v: _Vehicle, why: str) -> None:
    v.out.failure = why
    v.mission_state = "failed"
    v.q_d = None
    v.thrust_n = 0.0


def _control_tick(v: _Vehicle, t: float, ramp_s: float) -> None:
    st = v.mission_state
    if st in ("failed", "landed"):
        return
    snap = v.port.self_track.snapshot
    if snap is None:
        return
    c = v.cfg
    if st == ms.WARMUP:
        if v.step.phase != cs.IDLE:
            _begin(v, t, cs.IDLE, ms.WARMUP)
        if t >= WARMUP_S:
            _begin(v, t, cs.TAKEOFF, ms.TAKEOFF)
    elif st == ms.TAKEOFF:
        if t - v.t_phase_s > ramp_s and v.step.takeoff_done(snap[0]):
            v.out.takeoff_s = t - v.t_phase_s
            _begin(v, t, cs.TRACK, ms.TRACK)
        elif t - v.t_phase_s > ramp_s + TAKEOFF_EXTRA_S:
            _fail(v, "take-off timeout")
            return
    elif st == ms.LAND and v.step.touchdown:
        v.mission_state = "landed"
        v.q_d = None
        v.thrust_n = 0.0
        return
    if not v.step.fence.contains(snap[0]):
        _fail(v, "geofence: " + v.step.fence.violation(snap[0]))
        return
    tgt = v.port.target_track.snapshot
    fresh = v.port.target_track.fresh(t, c.safety.target_timeout_s)
    sp = v.step.step(t, snap[0], snap[2], snap[1], None if tgt is None else tgt[0], fresh, v.port.plan)
    if not sp.finite():
        _fail(v, "non-finite setpoint")
        return
    q_d = frames.euler_ned_deg_to_attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q_d[1] ** 2 + q_d[2] ** 2)))))
    if tilt > c.safety.max_tilt_deg + 0.5:
        v.out.tilt_violations += 1
    if v.sim.plant is None:
        q_d = limit_yaw_error(q_d, v.sim.state.q, MAX_YAW_ERROR_RAD)
    v.q_d = q_d
    v.thrust_n = min(1.0, max(0.0, sp.thrust_norm)) * v.sim.af.max_thrust_n
