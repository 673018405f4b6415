"""``flightd sim [SCENARIO.yaml] [--out DIR] [--duration S] [--live [--live-port P]]``: a whole
simulated mission.

Starts the simulator and one ``flightd run`` process per vehicle (the same command and config
format systemd uses), all on loopback: Zenoh in peer mode with explicit endpoints (no router),
MAVLink over UDP. Takes off, surrounds, lands, stops every process, then writes metrics and
figures into the run folder. With ``--live`` the simulator also serves the mission to the Foxglove
app as it flies (:mod:`sim.live`, drawn with the fleet's own formation radius and safety
distance). Exit status: 0 passed, 1 not passed (or the mission failed to run), 2 bad scenario
file. Runs on the main thread (the children are started from it, see :func:`sim.scenario.stack.spawn_logged`);
one more thread copies the simulator's output into its log.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import yaml

from flightd.errors import ConfigError
from flightd.io.portholders import PortInUse, check_free

# sim.config (pymavlink, through the autopilots) and the figures (matplotlib) are imported here,
# not where they are used, so that a missing simulator extra stops ``flightd sim`` before any
# process starts.
from sim.airframe import DEFAULT_AIRFRAME
from sim.config import DAEMON_REALTIME_PRIORITY, SIM_REALTIME_PRIORITY, load_config
from sim.ports import free_port
from sim.scenario import metrics as mx
from sim.scenario import mission_log
from sim.scenario.plots import write_all
from sim.scenario.progress import Progress, status_line
from sim.scenario.scenario import Scenario, load_scenario
from sim.scenario.stack import Proc, spawn_logged, stop_proc
from sim.world import truth_meta_path

#: daemon mission states in which a vehicle is flying the formation
TRACKING = {"track"}
#: states from which a vehicle will not fly again without a restart
FINAL = {"landed", "passive", "shutdown"}


@dataclass
class Ports:
    zenoh_sim: int
    zenoh_runner: int
    zenoh_vehicles: list[int]
    mavlink: list[int]
    mavlink_local: list[int]

    @staticmethod
    def allocate(n: int) -> Ports:
        tcp = set()
        while len(tcp) < n + 2:
            tcp.add(free_port(socket.SOCK_STREAM))
        udp = set()
        while len(udp) < 2 * n:
            udp.add(free_port(socket.SOCK_DGRAM))
        t, u = sorted(tcp), sorted(udp)
        return Ports(t[0], t[1], t[2:], u[:n], u[n:])

    def listed(self) -> list[tuple[str, int]]:
        """Every port as (proto, port), for :func:`flightd.io.portholders.check_free`."""
        tcp = [self.zenoh_sim, self.zenoh_runner, *self.zenoh_vehicles]
        return [("tcp", p) for p in tcp] + [("udp", p) for p in (*self.mavlink, *self.mavlink_local)]


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass
class RunFiles:
    out_dir: str
    sim_yaml: str
    fleet_yaml: str
    vehicle_yamls: list[str]
    truth_csv: str


def write_configs(sc: Scenario, out_dir: str, ports: Ports) -> RunFiles:
    """The simulator config, the fleet file and one vehicle file per drone, into ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    n = len(sc.vehicles)
    truth = os.path.join(out_dir, "truth.csv")
    sim_cfg = dict(sc.sim)
    # the mocap system and the autopilots run on their own hardware in the field: keep their
    # timing off the load of the daemons sharing this machine (refused: normal priority, said)
    sim_cfg.setdefault("realtime_priority", SIM_REALTIME_PRIORITY)
    sim_cfg.update(
        {
            "vehicles": [
                {
                    "flavour": v.autopilot,
                    "sysid": v.sysid,
                    "start_enu_m": list(v.start_m),
                    "yaw_enu_deg": v.yaw_deg,
                    "mavlink_port": ports.mavlink[k],
                    "mavlink_local_port": ports.mavlink_local[k],
                    "estimate": v.estimate,
                    **({"params": v.params} if v.params else {}),
                }
                for k, v in enumerate(sc.vehicles)
            ],
            "zenoh": {"mode": "peer", "listen": [_ep(ports.zenoh_sim)], "connect": [], "multicast": False},
            "truth_csv": {"path": truth, "rate_hz": 50.0},
            "target": sc.target,
            "disturbances": sc.disturbances,
        }
    )
    sim_yaml = os.path.join(out_dir, "sim.yaml")
    _dump(sim_yaml, sim_cfg, f"simulator config generated from scenario {sc.name}")
    fleet = json.loads(json.dumps(sc.fleet))  # deep copy
    # real-time priority as on a vehicle (configs/fleet-sim.yaml, the systemd unit)
    fleet.setdefault("control", {}).setdefault("realtime_priority", DAEMON_REALTIME_PRIORITY)
    fleet.setdefault("formation", {})["slots"] = n
    fleet_yaml = os.path.join(out_dir, "fleet.yaml")
    _dump(fleet_yaml, fleet, f"fleet settings shared by every vehicle of scenario {sc.name}")
    vehicle_yamls = []
    for k, v in enumerate(sc.vehicles):
        others = [u.sysid for u in sc.vehicles if u.sysid != v.sysid]
        connect = [_ep(ports.zenoh_sim), _ep(ports.zenoh_runner)] + [_ep(p) for p in ports.zenoh_vehicles[:k]]
        vehicle = {
            "id": v.sysid,
            "autopilot": v.autopilot,
            "mavlink_url": f"udpin://127.0.0.1:{ports.mavlink[k]}",
            # the simulated airframe, as an integrator would calibrate it on a real one
            "mass_kg": DEFAULT_AIRFRAME.mass_kg,
            "max_thrust_n": DEFAULT_AIRFRAME.max_thrust_n,
            "hover_thrust_norm": round(DEFAULT_AIRFRAME.hover_thrust_norm, 4),
        }
        if v.autopilot == "ardupilot":
            # the daemon must read thrust the way the autopilot's GUID_OPTIONS says it is read
            vehicle["ardupilot"] = {"guid_options_thrust": bool(int(v.params.get("GUID_OPTIONS", 0)) & 8)}
        vcfg = {
            "include": "fleet.yaml",
            "vehicle": vehicle,
            "zenoh": {"mode": "peer", "listen": [_ep(ports.zenoh_vehicles[k])], "connect": connect},
            "peers": others,
            "formation": {"slot": k},
            "log": {"dir": os.path.join(out_dir, f"uav{v.sysid}")},
        }
        path = os.path.join(out_dir, f"uav{v.sysid}.yaml")
        _dump(path, vcfg, f"flightd config of uav{v.sysid} (scenario {sc.name})")
        vehicle_yamls.append(path)
    return RunFiles(out_dir, sim_yaml, fleet_yaml, vehicle_yamls, truth)


def _dump(path: str, data: dict, comment: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(f"# {comment}\n")
        yaml.safe_dump(data, f, sort_keys=False)


def validate_generated(files: RunFiles) -> list[tuple[str, str, str]]:
    """Problems the simulator's and the daemon's own loaders find in the generated files."""
    from flightd.config import check_files

    probs: list[tuple[str, str, str]] = []
    try:
        load_config(files.sim_yaml)
    except ConfigError as e:
        probs.extend(e.problems)
    _, vp = check_files(files.vehicle_yamls)
    probs.extend(vp)
    return probs


# ---- processes ----------------------------------------------------------------------------


class MissionFailed(RuntimeError):
    """The mission could not be flown (a process died, a deadline passed)."""


# ---- watching the fleet -------------------------------------------------------------------


class FleetWatch:
    """Latest VehicleState of every daemon and the target's mocap pose, over Zenoh."""

    def __init__(self, ports: Ports, vehicle_ids: list[int]):
        from flightd.io import wire
        from flightd.io.bus import Bus, zenoh_config

        self._wire = wire
        self.ids = vehicle_ids
        self.bus = Bus.open(
            zenoh_config("peer", listen=[_ep(ports.zenoh_runner)], connect=[_ep(ports.zenoh_sim)])
        )
        self.states = self.bus.subscribe_latest(wire.state_key_expr(), None)
        self.target = self.bus.subscribe_latest(wire.mocap_key("target"), None)
        self.cmd_pub = self.bus.publisher(wire.command_key("all"), realtime=False)
        self.seq = 0

    def state(self, vid: int):
        got = self.states.latest(self._wire.state_key(vid))
        if got is None:
            return None
        try:
            return self._wire.decode_state(got[1])
        except Exception:  # a bad sample is the daemon's bug, not a reason to stop watching
            return None

    def target_xy(self) -> np.ndarray | None:
        from flightd.io.cdr import decode_pose_stamped

        got = self.target.latest()
        if got is None:
            return None
        try:
            return decode_pose_stamped(got[1]).position_m[:2]
        except Exception:
            return None

    def send(self, command: str) -> None:
        self.seq += 1
        self.cmd_pub.put(
            self._wire.encode_command(self._wire.Command(command, self.seq, time.time(), "flightd-sim"))
        )

    def close(self) -> None:
        self.bus.close()


def formation_error_m(states: dict, target_xy: np.ndarray | None, radius_m: float) -> float | None:
    """Largest |distance to target - d_iT| over the fleet (None before everything is known)."""
    if target_xy is None or not states or any(s is None for s in states.values()):
        return None
    return max(abs(math.dist(s.position_m[:2], target_xy) - radius_m) for s in states.values())


# ---- the mission ----------------------------------------------------------------------------


def _wait(pred, timeout_s: float, what: str, procs: list[Proc], period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for p in procs:
            if p.popen.poll() is not None:
                raise MissionFailed(
                    f"{p.name} exited with status {p.popen.returncode} while waiting for {what} "
                    f"(see {p.log_path})"
                )
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    raise MissionFailed(f"timed out after {timeout_s:g} s waiting for {what}")


@dataclass
class MissionTimes:
    """Wall-clock (time.time()) marks; truth.csv states the wall time of its t_s = 0."""

    start_cmd: float = math.nan
    all_tracking: float = math.nan
    land_cmd: float = math.nan
    all_landed: float = math.nan


def fly(
    sc: Scenario,
    files: RunFiles,
    ports: Ports,
    *,
    stop_event: threading.Event,
    progress: Progress | None = None,
    sim_args: list[str] | None = None,
) -> tuple[MissionTimes, list[Proc], dict]:
    """Run the processes and the mission; returns the marks, the processes and exit info.
    ``progress``: where the status line and the messages go (default: stdout). ``sim_args``:
    extra ``flightd-sim`` options (the live view's, :func:`live_sim_args`)."""
    progress = progress if progress is not None else Progress()
    print_fn = progress.message
    py = sys.executable
    ids = [v.sysid for v in sc.vehicles]
    times = MissionTimes()
    procs: list[Proc] = []
    info: dict = {"error": None, "exit_codes": {}}
    sim = spawn_logged(
        "sim",
        [py, "-m", "sim.cli", "--config", files.sim_yaml, *(sim_args or [])],
        files.out_dir,
        capture_stdout=True,
    )
    procs.append(sim)
    watch = None
    try:
        _wait(lambda: any(line.startswith("READY") for line in sim.lines), 60.0, "the simulator", procs)
        # the simulator's clock starts just before it reports READY: the fallback epoch of truth.csv
        info["sim_ready_wall_s"] = time.time()
        for line in sim.lines:
            if line.startswith("live view: "):
                info["live_url"] = line.split()[2]
                print_fn(f"[flightd sim] {line}")
        for vid, path in zip(ids, files.vehicle_yamls, strict=True):
            procs.append(
                spawn_logged(f"uav{vid}", [py, "-m", "flightd.cli", "run", "--config", path], files.out_dir)
            )
        watch = FleetWatch(ports, ids)
        radius = float(sc.fleet.get("formation", {}).get("target_distance_m", 1.5))

        def states():
            return {vid: watch.state(vid) for vid in ids}

        _wait(
            lambda: all(s is not None and s.mission_state == "ready" for s in states().values()),
            120.0,
            "every daemon to be ready",
            procs,
        )
        times.start_cmd = time.time()
        watch.send("start")
        print_fn(f"[flightd sim] all {len(ids)} vehicles ready: start")
        t0 = time.monotonic()
        last_print = 0.0
        phase = "takeoff"
        track_deadline = t0 + 90.0
        end_at = math.inf
        while True:
            if stop_event.is_set():
                raise MissionFailed("interrupted")
            for p in procs:
                if p.popen.poll() is not None:
                    raise MissionFailed(
                        f"{p.name} exited with status {p.popen.returncode} (see {p.log_path})"
                    )
            st = states()
            now = time.monotonic()
            if phase == "takeoff":
                if all(s is not None and s.mission_state in TRACKING for s in st.values()):
                    phase = "surround"
                    times.all_tracking = time.time()
                    end_at = now + sc.duration_s
                    print_fn(f"[flightd sim] all vehicles tracking: surrounding for {sc.duration_s:g} s")
                elif now > track_deadline:
                    raise MissionFailed(
                        "not every vehicle reached the track state within 90 s: "
                        + ", ".join(f"uav{v}={s.mission_state if s else '?'}" for v, s in st.items())
                    )
                bad = [
                    f"uav{v}: {s.mission_state} ({s.last_error})"
                    for v, s in st.items()
                    if s is not None and s.mission_state in ("failsafe", "passive")
                ]
                if bad:
                    raise MissionFailed("vehicle left the mission: " + "; ".join(bad))
            if now >= end_at:
                break
            if now - last_print >= progress.status_period_s:
                last_print = now
                progress.status(
                    status_line(
                        now - t0,
                        {v: s.mission_state if s else None for v, s in st.items()},
                        formation_error_m(st, watch.target_xy(), radius),
                        remaining_s=None if phase == "takeoff" else max(0.0, end_at - now),
                        phase=phase,
                        interactive=progress.interactive,
                    )
                )
            time.sleep(0.05)
        times.land_cmd = time.time()
        watch.send("land")
        print_fn("[flightd sim] land")
        _wait(
            lambda: all(
                s is not None and not s.armed and s.mission_state in FINAL | {"ready"}
                for s in states().values()
            ),
            90.0,
            "every vehicle to land and disarm",
            procs,
        )
        times.all_landed = time.time()
        print_fn("[flightd sim] all vehicles landed and disarmed")
    except MissionFailed as e:
        info["error"] = str(e)
        print_fn(f"[flightd sim] mission failed: {e}")
        if watch is not None:
            with contextlib.suppress(Exception):
                watch.send("land")
    finally:
        progress.close()
        if watch is not None:
            watch.close()
        # daemons first (they land if still flying), then the simulator
        for p in procs[1:]:
            info["exit_codes"][p.name] = stop_proc(p, 60.0)
        info["exit_codes"][sim.name] = stop_proc(sim, 15.0)
    return times, procs, info


# ---- after the flight ---------------------------------------------------------------------


def read_truth_meta(path: str) -> dict | None:
    """The sidecar of truth.csv (``truth.json``: its wall-clock epoch, frames), or None."""
    try:
        with open(truth_meta_path(path), encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def read_truth(path: str) -> tuple[mx.TruthTable, float | None]:
    """truth.csv → per-body arrays, and the wall-clock epoch of t_s = 0 when its sidecar (or,
    in runs made before the sidecar, a leading ``# wall_epoch_s=`` line) states it."""
    rows: dict[str, list[list[float]]] = {}
    meta = read_truth_meta(path)
    epoch = None
    if meta is not None and isinstance(meta.get("wall_epoch_s"), int | float):
        epoch = float(meta["wall_epoch_s"])
    with open(path, encoding="utf-8") as f:
        first = f.readline()
        if first.startswith("#"):
            for tok in first[1:].split():
                if tok.startswith("wall_epoch_s=") and epoch is None:
                    epoch = float(tok.split("=", 1)[1])
        else:
            f.seek(0)
        for r in csv.DictReader(f):
            rows.setdefault(r["body"], []).append(
                [float(r[k]) for k in ("t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")]
            )
    table = mx.TruthTable()
    for body, vals in rows.items():
        a = np.array(vals)
        table.bodies[body] = (a[:, 0], a[:, 1:4], a[:, 4:8])
    return table, epoch


def flight_log_files(out_dir: str, ids: list[int]) -> dict[int, list[str]]:
    """Every vehicle's MCAP flight logs in the run folder, in flight order."""
    out = {}
    for vid in ids:
        folder = os.path.join(out_dir, f"uav{vid}")
        if os.path.isdir(folder):
            out[vid] = [os.path.join(folder, n) for n in sorted(os.listdir(folder)) if n.endswith(".mcap")]
    return out


def read_flight_logs(out_dir: str, ids: list[int]) -> tuple[dict, dict]:
    """Planner references ``{vid: (t_wall_s, p_ref)}`` and setpoint forces ``{vid: (K,3)}`` from MCAP."""
    refs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    forces: dict[int, np.ndarray] = {}
    try:
        from flightd.io.flightlog import read_messages
    except ImportError:
        return refs, forces
    for vid in ids:
        folder = os.path.join(out_dir, f"uav{vid}")
        if not os.path.isdir(folder):
            continue
        t_ref, p_ref, f_sp = [], [], []
        for name in sorted(os.listdir(folder)):
            if not name.endswith(".mcap"):
                continue
            with contextlib.suppress(Exception):
                for topic, t_ns, msg in read_messages(os.path.join(folder, name)):
                    if topic == "/planner" and "p_d_m" in msg:
                        t_ref.append(t_ns * 1e-9)
                        p_ref.append(msg["p_d_m"])
                    elif topic == "/setpoint" and "force_n" in msg and not msg.get("note"):
                        # noted setpoints (idle, touchdown) are fixed idle thrust, not eq. 5 output
                        f_sp.append(msg["force_n"])
        if t_ref:
            refs[vid] = (np.array(t_ref), np.array(p_ref, dtype=float))
        if f_sp:
            forces[vid] = np.array(f_sp, dtype=float)
    return refs, forces


def evaluate(sc: Scenario, files: RunFiles, times: MissionTimes, info: dict) -> dict:
    """metrics.json content, plus the figures."""
    from flightd.config import load_vehicle_config
    from flightd.control.position import PositionController

    ids = [v.sysid for v in sc.vehicles]
    table, epoch = read_truth(files.truth_csv)
    traj = mx.trajectories_from_truth(table, {vid: f"uav{vid}" for vid in ids})
    t_sim0 = epoch if epoch is not None else info.get("sim_ready_wall_s", times.start_cmd)
    cfgs = [load_vehicle_config(p) for p in files.vehicle_yamls]
    form = cfgs[0].formation
    rate = form.circling_rate_rad_s * (1.0 if form.direction == "ccw" else -1.0)
    spec = mx.FormationSpec(form.target_distance_m, rate, cfgs[0].planner.safety_distance_m, form.altitude_m)
    window = None
    if math.isfinite(times.all_tracking) and math.isfinite(times.land_cmd):
        window = mx.Window(times.all_tracking - t_sim0 + sc.start_after_track_s, times.land_cmd - t_sim0)
    refs, forces = read_flight_logs(files.out_dir, ids)
    violations = 0
    for cfg in cfgs:
        if cfg.vehicle_id in forces:
            pc = PositionController(cfg.control.gains, cfg.mass_kg)
            fxy, fz = pc.force_bounds_n()
            violations += mx.count_bound_violations(
                forces[cfg.vehicle_id], cfg.mass_kg, fxy, fz, pc.gravity_m_s2
            )
    crashes = _crashes_from_sim_log(os.path.join(files.out_dir, "sim.log"))
    m = mx.compute_metrics(
        traj,
        spec,
        sc.criteria,
        window=window,
        scenario=sc.name,
        control_bound_violations=violations,
        crashes=crashes,
        extra={"mission_error": info.get("error"), "exit_codes": info.get("exit_codes", {})},
    )
    if info.get("error"):
        m["failures"].insert(0, f"mission: {info['error']}")
        m["passed"] = False
    if not forces:
        m["failures"].append("no setpoint forces in the flight logs: control bounds unchecked")
        m["passed"] = False
    bad_exit = {k: v for k, v in info.get("exit_codes", {}).items() if v != 0}
    if bad_exit:
        m["failures"].append(f"processes exited with non-zero status: {bad_exit}")
        m["passed"] = False
    m["truth"] = {
        "file": os.path.basename(files.truth_csv),
        **(read_truth_meta(files.truth_csv) or {"wall_epoch_s": t_sim0, "epoch_source": "runner"}),
    }
    try:
        mission_log.write_mission_log(
            os.path.join(files.out_dir, mission_log.MISSION_LOG),
            flight_log_files(files.out_dir, ids),
            table,
            t_sim0,
            spec.target_distance_m,
            scenario=sc.name,
        )
        m["mission_log"] = mission_log.MISSION_LOG
    except Exception as e:  # a broken flight log must not cost the run its metrics
        m["failures"].append(f"mission log not written: {type(e).__name__}: {e}")
        m["passed"] = False
    refs = {vid: (t - t_sim0, p) for vid, (t, p) in refs.items()}
    m["figures"] = [
        os.path.basename(p)
        for p in write_all(
            traj,
            files.out_dir,
            target_distance_m=spec.target_distance_m,
            safety_distance_m=spec.safety_distance_m,
            references=refs,
            name=sc.name,
        )
    ]
    return m


def _crashes_from_sim_log(path: str) -> int:
    try:
        with open(path, encoding="utf-8") as f:
            return sum(1 for line in f if "CRASH" in line.upper() and "crash detected" in line.lower())
    except OSError:
        return 0


def summary_table(m: dict) -> str:
    def fmt(v, unit=""):
        if v is None:
            return "n/a"
        if isinstance(v, float):
            return f"{v:.3f}{unit}"
        return f"{v}{unit}"

    rows = [
        ("scenario", m["scenario"]),
        ("vehicles", m["vehicles"]),
        ("duration", fmt(m["duration_s"], " s")),
        ("settle time", fmt(m["settle_time_s"], " s")),
        ("target distance RMS", fmt(m["target_distance_rms_m"], " m")),
        ("pair distance RMS", fmt(m["pair_distance_rms_m"], " m")),
        ("spacing error max", fmt(m["spacing_error_max_deg"], " deg")),
        ("min separation", fmt(m["min_separation_m"], " m")),
        ("max heading error", fmt(m["max_heading_error_deg"], " deg")),
        ("circling rate", f"{fmt(m['circling_rate_rad_s'])} rad/s (cmd {m['circling_rate_cmd_rad_s']:g})"),
        ("altitude error max", fmt(m.get("altitude_error_max_m"), " m")),
        ("control bound violations", m["control_bound_violations"]),
        ("collisions", m["collisions"]),
        ("passed", "yes" if m["passed"] else "NO"),
    ]
    w = max(len(k) for k, _ in rows)
    lines = [f"  {k:<{w}}  {v}" for k, v in rows]
    lines += [f"  ! {f}" for f in m.get("failures", [])]
    return "\n".join(lines)


def live_sim_args(files: RunFiles, port: int, host: str) -> list[str]:
    """The ``flightd-sim`` options that serve the live view on ``host:port`` and draw the fleet's
    formation radius and safety distance (as the daemons will load them from ``files``)."""
    from flightd.config import load_vehicle_config

    cfg = load_vehicle_config(files.vehicle_yamls[0])
    return [
        "--live",
        "--live-port",
        str(port),
        "--live-host",
        host,
        "--live-target-distance-m",
        repr(float(cfg.formation.target_distance_m)),
        "--live-safety-distance-m",
        repr(float(cfg.planner.safety_distance_m)),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="flightd sim", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "scenario", nargs="?", help="scenario YAML (default: the built-in two-drone moving-target run)"
    )
    ap.add_argument("--out", help="output folder (default: runs/<name>-<timestamp>)")
    ap.add_argument("--duration", type=float, help="seconds in formation before landing (overrides the file)")
    ap.add_argument(
        "--live",
        action="store_true",
        help="serve the mission to the Foxglove app as it flies (docs/live-view.md)",
    )
    ap.add_argument(
        "--live-port", type=int, default=8765, help="the live view's WebSocket port (default 8765)"
    )
    ap.add_argument(
        "--live-host", default="127.0.0.1", help="address the live view listens on (default 127.0.0.1)"
    )
    args = ap.parse_args(argv)
    try:
        sc = load_scenario(args.scenario)
        if args.duration is not None:
            if not (math.isfinite(args.duration) and args.duration > 0):
                raise ConfigError(
                    [("--duration", "", f"must be a positive number of seconds, got {args.duration}")]
                )
            sc.duration_s = args.duration
        out = args.out or os.path.join("runs", f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}")
        ports = Ports.allocate(len(sc.vehicles))
        files = write_configs(sc, os.path.abspath(out), ports)
        probs = validate_generated(files)
        if probs:
            raise ConfigError(probs)
        sim_args: list[str] = []
        if args.live:
            if not 1 <= args.live_port <= 65535:
                raise ConfigError([("--live-port", "", f"must be a port in 1..65535, got {args.live_port}")])
            sim_args = live_sim_args(files, args.live_port, args.live_host)
    except ConfigError as e:
        for f, k, why in e.problems:
            print(f"{f}: {k}: {why}" if k else f"{f}: {why}", file=sys.stderr)
        return 2
    try:
        # free when allocated; taken since (a leftover of a killed run that restarted?): refuse,
        # naming the holder, and each daemon checks its own ports again when it starts
        check_free(ports.listed() + ([("tcp", args.live_port)] if args.live else []))
    except PortInUse as e:
        print(f"[flightd sim] refusing to start: {e}", file=sys.stderr)
        return 1
    print(f"[flightd sim] scenario {sc.name}: {len(sc.vehicles)} vehicles, output in {files.out_dir}")
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        times, _procs, info = fly(sc, files, ports, stop_event=stop, sim_args=sim_args)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    try:
        m = evaluate(sc, files, times, info)
    except (OSError, KeyError, ValueError) as e:
        print(f"[flightd sim] could not evaluate the run: {e}", file=sys.stderr)
        return 1
    with open(os.path.join(files.out_dir, "metrics.json"), "w", encoding="utf-8") as f:
        json.dump(m, f, indent=2)
    print(summary_table(m))
    print(
        f"[flightd sim] wrote {files.out_dir}: metrics.json, truth.csv, flight logs, "
        + (f"{m['mission_log']}, " if m.get("mission_log") else "")
        + ", ".join(m["figures"])
    )
    return 0 if m["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
