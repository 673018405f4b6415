"""The simulated world: vehicles with their autopilots and MAVLink endpoints, the ground target,
disturbances, motion capture, ground-truth recording, and the Zenoh status/command keys.

One :meth:`World.step` advances every vehicle by one physics tick (``1 / physics_hz``) and
does everything that is due at that sim time (telemetry, mocap frames, truth rows, status).
:meth:`World.poll_io` drains MAVLink sockets and Zenoh commands between ticks. Both run on one
thread (the real-time loop's); Zenoh callbacks only enqueue.

Pilot takeover / test hooks: a JSON command on ``sim/<sysid>/cmd`` (``status.cmd_key``):
``{"set_mode": "POSCTL"}`` (a mode name of the vehicle's flavour, or POSITION / HOLD / LAND /
OFFBOARD aliases), ``{"push": {"displacement_m": [e, n, u]}}`` or
``{"push": {"impulse_n_s": [e, n, u]}}`` (ENU), and the autopilot refusing:
``{"refuse": {"arm": true}}`` denies every arm request, ``{"refuse": {"offboard": true}}``
denies entering the offboard mode by command (PX4 OFFBOARD, ArduPilot GUIDED / GUIDED_NOGPS),
``{"refuse": {"silent": true}}`` leaves every arm/disarm, mode, take-off, land and return
command unanswered and not carried out (an autopilot that never answers),
``{"refuse": {"intervals": true}}`` answers DENIED to every SET_MESSAGE_INTERVAL and keeps its
stream rates (an autopilot that will not change them); each key is set on
its own, ``false`` undoes it. The autopilot's counters (status) count ``arm_requests``,
``mode_requests`` and ``commands_unanswered``. A MAVLink client may equally send DO_SET_MODE to
the vehicle's local port: commands from every client are obeyed.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from flightd.geometry import quaternion as quat
from sim.autopilot import Autopilot, make_autopilot
from sim.config import SimConfig, VehicleConfig
from sim.mavlink_endpoint import MavlinkEndpoint
from sim.vehicle import BatchPhysics, BatchPlantPhysics, SimVehicle, _airframe_key, plant_key

log = logging.getLogger(__name__)

#: without the compiled plant (sim.plant.CompiledPlant), vehicles with an own inner loop are
#: batched from this many of one plant up: the vectorised plant has a fixed cost of a few hundred
#: NumPy calls per step, which below it exceeds the Python plant's per-vehicle cost (timings:
#: benchmarks/RESULTS.md); with it, every vehicle steps its own compiled plant
PLANT_BATCH_MIN = 8


#: the columns of the truth CSV
TRUTH_COLUMNS = ("t_s", "body", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")


def truth_meta_path(csv_path: str) -> str:
    """The sidecar of a truth CSV: ``truth.csv`` → ``truth.json``."""
    root, ext = os.path.splitext(csv_path)
    return (root if ext.lower() == ".csv" else csv_path) + ".json"


def truth_meta(epoch_s: float) -> dict:
    """What the truth CSV's numbers mean: its clock's wall-time epoch, frames and units."""
    return {
        "wall_epoch_s": round(epoch_s, 6),
        "t_s": "simulation seconds; the Unix time of a row is wall_epoch_s + t_s",
        "frame": "ENU",
        "body_frame": "FLU",
        "quaternion": "wxyz, body to world",
        "position_unit": "m",
        "columns": list(TRUTH_COLUMNS),
    }


@dataclass
class WorldVehicle:
    cfg: VehicleConfig
    vehicle: SimVehicle
    autopilot: Autopilot
    endpoint: MavlinkEndpoint | None = None


def make_target(raw: dict):
    """The ground target from its config (``sim.target.target_from_config``)."""
    from sim.target import target_from_config

    return target_from_config(raw)


def make_disturbances(raw: list):
    if not raw:
        return None
    from sim.disturbances import disturbances_from_config

    return disturbances_from_config(raw)


class World:
    """Everything simulated. ``network=False`` builds it without sockets or Zenoh (for tests of
    the physics/autopilot and for benchmarks). ``compiled_plant``: as
    :class:`sim.vehicle.SimVehicle`'s ``compiled`` (None: the compiled plant where built)."""

    def __init__(
        self,
        cfg: SimConfig,
        *,
        network: bool = True,
        epoch_s: float | None = None,
        batch: bool = True,
        compiled_plant: bool | None = None,
    ):
        self.cfg = cfg
        self.dt_s = 1.0 / cfg.physics_hz
        self.t_s = 0.0
        self.steps = 0
        self.epoch_s = time.time() if epoch_s is None else float(epoch_s)
        self._truth_header_done = False
        self.network = network
        self.target = make_target(cfg.target)
        self.disturbances = make_disturbances(cfg.disturbances)
        #: a drag's displacement [m, ENU], fixed when it starts, by ``id`` of its push
        self._drag_m: dict[int, np.ndarray] = {}
        self.vehicles: list[WorldVehicle] = []
        for vc in cfg.vehicles:
            v = SimVehicle(
                vc.airframe,
                vc.start_enu_m,
                math.radians(vc.yaw_enu_deg),
                math.radians(vc.start_roll_deg),
                vc.estimate,
                inner_loop=vc.inner_loop,
                compiled=compiled_plant,
            )
            wv = WorldVehicle(vc, v, None)  # type: ignore[arg-type]
            wv.autopilot = make_autopilot(
                vc.flavour,
                v,
                vc.sysid,
                self._sender(wv),
                params=vc.params,
                telemetry_hz=vc.telemetry_hz,
                home_lla=(cfg.home.lat_deg, cfg.home.lon_deg, cfg.home.alt_m),
            )
            self.vehicles.append(wv)
        self.by_sysid = {wv.cfg.sysid: wv for wv in self.vehicles}
        # vehicles of one airframe share a vectorised physics step (sim.batch); batch=False keeps
        # the scalar reference path (sim.dynamics.step + AttitudeController) per vehicle
        self.groups: list[tuple[list[WorldVehicle], BatchPhysics | BatchPlantPhysics]] = []
        if batch:
            by_af: dict[tuple, list[WorldVehicle]] = {}
            for wv in self.vehicles:
                v = wv.vehicle
                # eq. 16 (sim.batch) and an autopilot's own plant (sim.batch_plant) batch apart
                key = _airframe_key(v.af) if v.plant is None else plant_key(v.af, v.inner_loop)
                by_af.setdefault(key, []).append(wv)
            for members in by_af.values():
                vs = [wv.vehicle for wv in members]
                # numpy's per-call overhead makes small batches slower than the scalar path
                if vs[0].plant is None and len(members) >= 2:
                    self.groups.append((members, BatchPhysics(vs)))
                elif (
                    vs[0].plant is not None
                    and vs[0].compiled_plant is None
                    and len(members) >= PLANT_BATCH_MIN
                ):
                    self.groups.append((members, BatchPlantPhysics(vs)))
        grouped = {id(wv) for members, _ in self.groups for wv in members}
        self._singles = [wv for wv in self.vehicles if id(wv) not in grouped]
        self._zero_force = np.zeros(3)
        self.bus = None
        self._pubs: dict[str, object] = {}
        self._subs: list = []
        self.mocap = None
        self._cmds: deque[tuple[int, bytes]] = deque(maxlen=256)
        self.counters = {"zenoh_cmds": 0, "zenoh_cmd_errors": 0, "truth_rows": 0}
        self.last_cmd_error: str | None = None
        self._truth_f = None
        self._truth_next_s = 0.0
        self._status_next_s = 0.0
        self._print_next_s = cfg.status.print_period_s
        self.loop_stats: dict = {}
        #: the real-time loop's counters (:meth:`sim.realtime.RealtimeLoop.stats`), read into
        #: :attr:`loop_stats` when a status is made rather than at physics rate
        self.loop_stats_fn: Callable[[], dict] | None = None
        self.print_fn = None
        self._lock = threading.Lock()

    # ----- setup ------------------------------------------------------------------------
    def _sender(self, wv: WorldVehicle):
        def send(msg) -> None:
            if wv.endpoint is not None:
                wv.endpoint.send(msg)

        return send

    def open(self) -> None:
        """Bind every MAVLink endpoint, open Zenoh (mocap, status, commands), open truth.csv."""
        try:
            if self.network:
                for wv in self.vehicles:
                    wv.endpoint = MavlinkEndpoint(
                        wv.cfg.sysid,
                        wv.cfg.mavlink_port,
                        wv.cfg.mavlink_local_port,
                        on_message=wv.autopilot.handle,
                    )
                if self.cfg.zenoh.enabled:
                    self._open_zenoh()
            if self.cfg.truth_csv.path:
                self._truth_f = open(self.cfg.truth_csv.path, "w", encoding="utf-8", buffering=1 << 16)
                # header and first row wait for anchor_wall_clock (or the first step)
        except Exception:
            self.close()
            raise

    def _open_zenoh(self) -> None:
        from flightd.io.bus import Bus, zenoh_config
        from sim.mocap import MocapSystem

        z = self.cfg.zenoh
        self.bus = Bus.open(
            zenoh_config(
                mode=z.mode,
                listen=z.listen,
                connect=z.connect,
                multicast=z.multicast,
                config_file=z.config_file,
            )
        )
        if self.cfg.mocap.enabled:
            self.mocap = MocapSystem(self.cfg.mocap, self._put, seed=self.cfg.seed, epoch_s=self.epoch_s)
        st = self.cfg.status
        for wv in self.vehicles:
            sysid = wv.cfg.sysid
            key = st.cmd_key.format(sysid=sysid)
            # keep the subscriber object: dropping it undeclares the subscription
            self._subs.append(
                self.bus.session.declare_subscriber(key, lambda s, sid=sysid: self._on_cmd(sid, s))
            )

    def _put(self, key: str, payload: bytes) -> bool:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.bus.publisher(key, realtime=True)
        return pub.put(payload)

    def _on_cmd(self, sysid: int, sample) -> None:
        # Zenoh thread: only enqueue; the loop thread applies it between ticks
        try:
            self._cmds.append((sysid, bytes(sample.payload.to_bytes())))
        except Exception as e:
            log.warning("bad zenoh command sample: %s", e)

    def fds(self) -> list:
        return [wv.endpoint for wv in self.vehicles if wv.endpoint is not None]

    def close(self) -> None:
        for wv in self.vehicles:
            if wv.endpoint is not None:
                wv.endpoint.close()
                wv.endpoint = None
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # session already closed
                pass
        self._subs.clear()
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self._truth_f is not None:
            try:
                self._truth_f.close()
            except OSError:
                pass
            self._truth_f = None

    # ----- commands ---------------------------------------------------------------------
    def apply_command(self, sysid: int, payload: bytes) -> str | None:
        """Apply one JSON command to vehicle ``sysid``; returns an error text or None."""
        wv = self.by_sysid.get(sysid)
        if wv is None:
            return f"no vehicle with sysid {sysid}"
        try:
            if len(payload) > 4096:
                raise ValueError("payload larger than 4096 bytes")
            obj = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as e:
            return f"command is not JSON: {e}"
        if not isinstance(obj, dict) or not obj:
            return "command must be a non-empty JSON object"
        for k in obj:
            if k not in ("set_mode", "push", "refuse"):
                return f"unknown command key {k!r} (allowed: set_mode, push, refuse)"
        ap = wv.autopilot
        if "refuse" in obj:
            r = obj["refuse"]
            if (
                not isinstance(r, dict)
                or not r
                or any(k not in ap.refuse or not isinstance(v, bool) for k, v in r.items())
            ):
                return f"refuse must be an object of {sorted(ap.refuse)} to true/false, got {r!r}"
            ap.refuse.update(r)
        if "set_mode" in obj:
            name = ap.resolve_mode_name(obj["set_mode"]) if isinstance(obj["set_mode"], str) else None
            if name is None:
                modes = ", ".join(ap.MODES)
                return f"set_mode: unknown mode {obj['set_mode']!r} for {ap.FLAVOUR} (modes: {modes})"
            ok, why = ap.set_mode(name, "pilot")
            if not ok:
                return f"set_mode {name} refused: {why}"
        if "push" in obj:
            p = obj["push"]
            if not isinstance(p, dict) or not p or any(k not in ("displacement_m", "impulse_n_s") for k in p):
                return "push must be an object with displacement_m and/or impulse_n_s"
            vals = {}
            for k, v in p.items():
                if (
                    not isinstance(v, list)
                    or len(v) != 3
                    or not all(
                        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
                    )
                ):
                    return f"push.{k} must be 3 finite numbers (ENU), got {v!r}"
                vals[k] = np.array(v, dtype=float)
            wv.vehicle.push(vals.get("displacement_m"), vals.get("impulse_n_s"))
        return None

    # ----- per tick ---------------------------------------------------------------------
    def poll_io(self) -> None:
        """Drain every MAVLink socket and queued Zenoh command (never blocks)."""
        for wv in self.vehicles:
            if wv.endpoint is not None:
                wv.endpoint.poll()
        self._apply_queued_commands()

    def _apply_queued_commands(self) -> None:
        while self._cmds:
            sysid, payload = self._cmds.popleft()
            self.counters["zenoh_cmds"] += 1
            err = self.apply_command(sysid, payload)
            if err:
                self.counters["zenoh_cmd_errors"] += 1
                self.last_cmd_error = err
                log.warning("sim/%s/cmd: %s", sysid, err)

    def _apply_disturbances(self, t0_s: float, t1_s: float) -> None:
        d = self.disturbances
        if d is None:
            return
        for push in d.pushes_between(t0_s, t1_s):
            wv = self.by_sysid.get(push.vehicle_id)
            if wv is None:
                continue
            if push.duration_s > 0:
                # a drag: its displacement, fixed now, is covered by the steps below
                wv.vehicle.push(None, push.impulse_n_s)
                other = self.by_sysid.get(push.towards_vehicle_id)
                disp = push.displacement_m
                if other is not None:
                    disp = push.displacement_towards(wv.vehicle.state.p_m, other.vehicle.state.p_m)
                self._drag_m[id(push)] = np.zeros(3) if disp is None else np.asarray(disp, dtype=float)
                continue
            wv.vehicle.push(push.displacement_m, push.impulse_n_s)
            other = self.by_sysid.get(push.towards_vehicle_id)
            if other is not None:
                wv.vehicle.push(push.displacement_towards(wv.vehicle.state.p_m, other.vehicle.state.p_m))
        for push, factor in d.drags_at(t0_s, t1_s - t0_s):
            wv = self.by_sysid.get(push.vehicle_id)
            disp = self._drag_m.get(id(push))
            if wv is None or disp is None:
                continue
            # the hand holds the vehicle: its horizontal velocity is the hand's for this step
            # (the vertical is its own), so the estimate and the IMU see the motion mocap sees
            wv.vehicle.state.v_m_s[:2] = disp[:2] * (factor / push.duration_s)
        for wv in self.vehicles:
            wv.vehicle.ext_force_n = np.asarray(d.force_at(t1_s, wv.cfg.sysid), dtype=float)

    def step(self) -> None:
        """One physics tick of every vehicle, then everything due at the new sim time."""
        dt = self.dt_s
        t0 = self.t_s
        t1 = (self.steps + 1) * dt
        if self._truth_f is not None and not self._truth_header_done:
            self._start_truth()
        if self._cmds:
            # Zenoh commands arrive without waking the loop's select: apply them here
            self._apply_queued_commands()
        self._apply_disturbances(t0, t1)
        for members, phys in self.groups:
            phys.step(dt, [wv.autopilot.control(t0, dt) for wv in members])
        for wv in self._singles:
            q_d, thrust_n = wv.autopilot.control(t0, dt)
            wv.vehicle.step(dt, q_d, thrust_n)
        self.steps += 1
        self.t_s = t1
        for wv in self.vehicles:
            wv.autopilot.after_step(t1, dt)
        # The mocap frame leaves before the MAVLink telemetry of the same tick: every stream is
        # due together at multiples of 0.1 s (10, 30 and 50 Hz), and encoding all vehicles'
        # telemetry first would make those frames late (benchmarks/RESULTS.md).
        if self.mocap is not None:
            self.mocap.tick(t1, self.body_poses)
        for wv in self.vehicles:
            wv.autopilot.emit_telemetry(t1)
        if self._truth_f is not None and t1 + 1e-9 >= self._truth_next_s:
            self._truth_next_s += 1.0 / self.cfg.truth_csv.rate_hz
            self._write_truth(t1)
        st = self.cfg.status
        if self.bus is not None and st.rate_hz > 0 and t1 + 1e-9 >= self._status_next_s:
            self._status_next_s = t1 + 1.0 / st.rate_hz
            self._put(st.key, json.dumps(self.status()).encode())
        if self.print_fn is not None and st.print_period_s > 0 and t1 >= self._print_next_s:
            self._print_next_s = t1 + st.print_period_s
            self.print_fn(self.status_line())

    def output_due(self, ahead: int) -> bool:
        """True when the ``ahead``-th step from now (0 = the next) publishes mocap: the real-time
        loop runs that step at its own deadline (see :class:`sim.realtime.RealtimeLoop`)."""
        if self.mocap is None:
            return False
        return self.mocap.output_due((self.steps + 1 + ahead) * self.dt_s)

    def target_pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        p, _v, yaw = self.target.pose_at(t_s)
        return np.asarray(p, dtype=float), quat.from_yaw(float(yaw))

    def body_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``{body: (p_m, q)}`` ENU/FLU truth of every vehicle and (if configured) the target."""
        # no copies: the mocap encodes (or perturbs into new arrays) at once, within this tick
        out = {wv.cfg.body: (wv.vehicle.state.p_m, wv.vehicle.state.q) for wv in self.vehicles}
        if self.cfg.mocap.include_target:
            out["target"] = self.target_pose(self.t_s)
        return out

    def anchor_wall_clock(self) -> None:
        """Tie sim time to wall time now: call just before the real-time loop starts.

        The epoch (wall time of sim t = 0) was taken at construction; opening MAVLink and Zenoh
        takes ~0.1 s more, and mocap stamps (``epoch_s + t_s``) and truth.csv's ``wall_epoch_s``
        would then lie that much in the past. A mocap system stamps capture time."""
        self.epoch_s = time.time() - self.t_s
        if self.mocap is not None:
            self.mocap.epoch_s = self.epoch_s
        if self._truth_f is not None and not self._truth_header_done:
            self._start_truth()

    def _start_truth(self) -> None:
        self._truth_header_done = True
        # the CSV stays plain (one header row) so that any CSV reader takes it as it is
        with open(truth_meta_path(self.cfg.truth_csv.path), "w", encoding="utf-8") as f:
            json.dump(truth_meta(self.epoch_s), f, indent=2)
        self._truth_f.write(",".join(TRUTH_COLUMNS) + "\n")
        self._write_truth(self.t_s)
        self._truth_next_s = self.t_s + 1.0 / self.cfg.truth_csv.rate_hz

    def _write_truth(self, t_s: float) -> None:
        f = self._truth_f
        rows = [(wv.cfg.body, wv.vehicle.state.p_m, wv.vehicle.state.q) for wv in self.vehicles]
        p, q = self.target_pose(t_s)
        rows.append(("target", p, q))
        f.write(
            "".join(
                f"{t_s:.4f},{b},{pp[0]:.5f},{pp[1]:.5f},{pp[2]:.5f},{qq[0]:.6f},{qq[1]:.6f},{qq[2]:.6f},{qq[3]:.6f}\n"
                for b, pp, qq in rows
            )
        )
        self.counters["truth_rows"] += len(rows)

    # ----- status -----------------------------------------------------------------------
    def _refresh_loop_stats(self) -> None:
        if self.loop_stats_fn is not None:
            self.loop_stats = self.loop_stats_fn()

    def status(self) -> dict:
        self._refresh_loop_stats()
        out = {
            "t_s": round(self.t_s, 4),
            "steps": self.steps,
            "loop": dict(self.loop_stats),
            "vehicles": [],
            "counters": dict(self.counters),
            "last_cmd_error": self.last_cmd_error,
        }
        for wv in self.vehicles:
            s = wv.autopilot.status()
            if wv.endpoint is not None:
                s["link"] = dict(wv.endpoint.counters)
            out["vehicles"].append(s)
        if self.mocap is not None:
            out["mocap"] = dict(self.mocap.counters)
        return out

    def status_line(self) -> str:
        self._refresh_loop_stats()
        parts = [f"STATUS t={self.t_s:.1f}s"]
        ls = self.loop_stats
        if ls:
            parts.append(f"lag={ls.get('lag_ms', 0.0):.1f}ms skipped={ls.get('skipped_steps', 0)}")
        for wv in self.vehicles:
            ap = wv.autopilot
            p = wv.vehicle.state.p_m
            c = ap.counters
            parts.append(
                f"uav{ap.sysid}:{ap.mode}{'/ARMED' if ap.armed else ''}{'/CRASHED' if ap.crashed else ''}"
                f" z={p[2]:.2f} nan_sp={c['nan_setpoints']} bad_frames="
                f"{wv.endpoint.counters['bad_frames'] if wv.endpoint else 0}"
            )
        return " ".join(parts)
