"""Vehicle configuration: load, validate and report every problem at once.

One YAML file per vehicle. It may name a shared fleet file with ``include: FILE`` (relative to
the vehicle file); the fleet file supplies defaults for every section and the vehicle file's
values win (a deep merge, lists replaced whole). The full key reference is in ``docs/daemon.md``.

:func:`load_vehicle_config` returns a :class:`VehicleConfig` or raises
:class:`flightd.errors.ConfigError` whose ``problems`` are ``(file, key_path, reason)`` triples,
one per problem (unknown key, wrong type, out-of-range value, violated gain condition, ...).
:func:`check_files` adds the cross-file checks of a fleet (duplicate vehicle id, duplicate slot,
port clash) and is what ``flightd check`` runs.

Units are in the key names (``_m``, ``_s``, ``_hz``, ``_deg``, ``_rad_s``). World frame ENU.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml

from flightd.control.position import PositionGains, position_gain_violations
from flightd.errors import ConfigError
from flightd.vehicle.schedule import MocapLockedSchedule

# ---------------------------------------------------------------------------------------------
# Schema: a tree of dicts whose leaves are Field. Defaults live here and only here.
# ---------------------------------------------------------------------------------------------

_MISSING = object()


@dataclass(frozen=True)
class Field:
    """One leaf key: accepted kind, default (``_MISSING`` = required), bounds and choices.

    kind: "int", "float", "bool", "str", "vec3" (3 floats), "float_or_vec3", "list_str",
    "list_int", "str_or_null".
    """

    kind: str
    default: Any = _MISSING
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple | None = None
    doc: str = ""


def _pos(default, hi=None, doc=""):
    return Field("float", default, lo=0.0, lo_open=True, hi=hi, doc=doc)


SCHEMA: dict[str, Any] = {
    "include": Field("str_or_null", None, doc="fleet file with shared defaults"),
    "vehicle": {
        "id": Field("int", _MISSING, lo=1, hi=254, doc="MAVLink system id; body name uav<id>"),
        "autopilot": Field("str", "px4", choices=("px4", "ardupilot")),
        "mavlink_url": Field("str", _MISSING, doc="MAVSDK connection URL, e.g. udpin://127.0.0.1:14541"),
        "connect_timeout_s": _pos(60.0),
        "mass_kg": _pos(1.0),
        "max_thrust_n": _pos(20.0),
        "hover_thrust_norm": Field("float", 0.5, lo=0.05, hi=0.95),
        "ardupilot": {
            "guided_mode": Field("str", "guided", choices=("guided", "guided_nogps")),
            "guid_options_thrust": Field(
                "bool", False, doc="GUID_OPTIONS bit 3 set: thrust is thrust, else a climb rate"
            ),
            "climb_rate_max_m_s": _pos(2.5, doc="PILOT_SPEED_UP/DN: climb rate at thrust 1 / 0"),
        },
    },
    "zenoh": {
        "mode": Field("str", "peer", choices=("peer", "client", "router")),
        "listen": Field("list_str", []),
        "connect": Field("list_str", []),
        "multicast": Field("bool", False),
        "config_file": Field("str_or_null", None, doc="Zenoh JSON5 file; listen/connect still apply"),
    },
    "mocap": {
        "self_key": Field("str", "", doc="default mocap/uav<id>/pose"),
        "target_key": Field("str", "mocap/target/pose"),
        "forward": Field("bool", True, doc="forward self pose to the autopilot (mocap plugin)"),
        "forward_rate_hz": Field("float", 40.0, lo=30.0, hi=50.0),
    },
    "peers": Field("list_int", []),
    "formation": {
        "slots": Field("int", 1, lo=1, hi=32),
        "slot": Field("int", 0, lo=0, hi=31),
        "target_distance_m": _pos(1.5, hi=50.0),
        "circling_rate_rad_s": Field("float", 0.3, lo=0.0, hi=2.0),
        "direction": Field("str", "ccw", choices=("ccw", "cw")),
        "altitude_m": _pos(1.5, hi=50.0),
    },
    "planner": {
        "rate_hz": Field("float", 20.0, lo=1.0, hi=100.0),
        "safety_distance_m": _pos(1.0),
        "rho": _pos(1.0),
        "gamma": _pos(0.2),
        "tie_break": Field("float", 0.1, lo=0.0, hi=10.0),
        "max_speed_m_s": _pos(0.5, hi=10.0),
        "particles": Field("int", 40, lo=2, hi=1000),
        "iterations": Field("int", 30, lo=1, hi=1000),
        "inertia": Field("float", 0.7, lo=0.0, hi=2.0),
        "cognitive": Field("float", 1.5, lo=0.0, hi=5.0),
        "social": Field("float", 1.5, lo=0.0, hi=5.0),
        "seed": Field("int", 0, lo=0, hi=2**31 - 1),
        "collision_margin_m": Field("float", 0.1, lo=0.0, hi=5.0),
        "collision_weight": _pos(10.0),
        "target_feedforward": Field("bool", True),
        "own_position": Field(
            "str",
            "reference",
            choices=("reference", "measured"),
            doc="p_i given to the planner: the last reference (smooth) or the mocap",
        ),
        "reanchor_distance_m": _pos(0.3, hi=10.0, doc="reference mode: re-anchor on the mocap beyond this"),
    },
    "control": {
        "rate_hz": Field("float", 100.0, lo=20.0, hi=500.0),
        "k_t": Field("float_or_vec3", [1.0, 1.0, 1.0]),
        "k_a": Field("float_or_vec3", [2.0, 2.0, 2.0]),
        "k_b": Field("float_or_vec3", [1.0, 1.0, 1.0]),
        "a_xy": _pos(3.0),
        "a_z": _pos(4.0),
        "b_xy": _pos(1.0),
        "b_z": _pos(1.0),
        "velocity_filter_tau_s": Field("float", 0.04, lo=0.0, hi=1.0),
        "takeoff_rate_m_s": _pos(0.5, hi=5.0),
        "landing_rate_m_s": _pos(0.4, hi=5.0),
        "idle_thrust_norm": Field("float", 0.05, lo=0.0, hi=0.3),
        "realtime_priority": Field(
            "int", 0, lo=0, hi=99, doc="SCHED_FIFO: control thread P, Zenoh P+1, the rest P-10"
        ),
        "trigger": Field(
            "str",
            "timer",
            choices=("timer", "mocap"),
            doc="tick on a free timer, or phase-locked to own mocap",
        ),
        "mocap_window_ms": Field(
            "float",
            1.5,
            lo=0.2,
            hi=5.0,
            doc="trigger mocap: how long a tick waits past a sample's expected arrival",
        ),
        "mocap_hold_ms": Field(
            "float",
            1.0,
            lo=-5.0,
            hi=5.0,
            doc="trigger mocap: a tick never fires before this long past the expected arrival "
            "(-window .. window)",
        ),
    },
    "mission": {
        "autostart": Field("bool", False),
        "setpoint_warmup_s": Field("float", 1.2, lo=1.0, hi=10.0),
        "takeoff_tolerance_m": _pos(0.1, hi=1.0),
        "ground_altitude_m": _pos(0.15, hi=2.0),
        "land_timeout_s": _pos(30.0),
        "disarm_timeout_s": _pos(10.0),
        "shutdown_timeout_s": _pos(40.0),
        "arm_retries": Field("int", 3, lo=1, hi=20),
    },
    "safety": {
        "geofence_min_m": Field("vec3", [-10.0, -10.0, -0.5]),
        "geofence_max_m": Field("vec3", [10.0, 10.0, 5.0]),
        "mocap_timeout_s": _pos(0.3, hi=5.0),
        "target_timeout_s": _pos(0.5, hi=10.0),
        "peer_timeout_s": _pos(1.0, hi=30.0),
        "peer_forget_s": _pos(10.0, hi=600.0),
        "max_tilt_deg": Field("float", 35.0, lo=1.0, hi=80.0),
        "failsafe": Field("str", "land", choices=("land", "hold")),
        "loop_budget_s": _pos(0.1, hi=5.0),
    },
    "state": {
        "publish_rate_hz": Field("float", 25.0, lo=20.0, hi=200.0),
    },
    "log": {
        "dir": Field("str", "runs/flightd"),
        "level": Field("str", "INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR")),
        "flight_log": Field("bool", True),
    },
    "debug": {
        "allow_stall": Field("bool", False, doc="test hook: accept the debug_stall command"),
    },
}

_DOCS = {
    "vehicle.autopilot": "autopilot flavour (mode numbers, thrust semantics)",
    "vehicle.connect_timeout_s": "wait for the autopilot per attempt, then retry",
    "vehicle.mass_kg": "vehicle mass for eq. (5)",
    "vehicle.max_thrust_n": "collective thrust at thrust 1.0 (worst-case thrust check)",
    "vehicle.hover_thrust_norm": "thrust (0..1) that holds hover (PX4 MPC_THR_HOVER); simulator: 0.49",
    "vehicle.ardupilot.guided_mode": "GUIDED or GUIDED_NOGPS (set after MAVSDK's offboard start)",
    "zenoh.mode": "Zenoh session mode",
    "zenoh.listen": "own endpoints, e.g. tcp/127.0.0.1:7451 (always explicit)",
    "zenoh.connect": "endpoints to connect to (mocap bridge, peers, ground station)",
    "zenoh.multicast": "multicast scouting (off: it would scout every interface)",
    "mocap.target_key": "key of the target's CDR PoseStamped",
    "mocap.forward_rate_hz": "rate of VISION_POSITION_ESTIMATE to the autopilot",
    "peers": "vehicle ids of the other vehicles of the fleet",
    "formation.slots": "vehicles in the formation (= 1 + number of peers)",
    "formation.slot": "own slot (unique in the fleet)",
    "formation.target_distance_m": "d_iT: circle radius around the target",
    "formation.circling_rate_rad_s": "angular speed around the target (>= 0)",
    "formation.direction": "ccw (seen from above, ENU) or cw",
    "formation.altitude_m": "z_d: ENU altitude of the formation",
    "planner.rate_hz": "PSO planning rate",
    "planner.safety_distance_m": "c: minimum distance to any other vehicle",
    "planner.rho": "weight of the target-distance term",
    "planner.gamma": "gamma of a_ij = 1 + exp((c - d)/gamma)",
    "planner.tie_break": "lambda |h - eta| (deviation from the paper)",
    "planner.max_speed_m_s": "PSO box: |h| <= max_speed * period per axis",
    "planner.particles": "PSO particles",
    "planner.iterations": "PSO iterations per step (bounded time)",
    "planner.inertia": "PSO inertia weight",
    "planner.cognitive": "PSO cognitive weight",
    "planner.social": "PSO social weight",
    "planner.seed": "PSO random seed (reproducible runs)",
    "planner.collision_margin_m": "collision hinge starts at c + margin",
    "planner.collision_weight": "kappa: slope of the collision hinge",
    "planner.target_feedforward": "use the target's velocity to predict the next step",
    "control.rate_hz": "attitude + thrust setpoints per second",
    "control.k_t": "K_t diagonal (scalar or [x, y, z]), eq. (5)",
    "control.k_a": "K_a diagonal, eq. (5)",
    "control.k_b": "K_b diagonal, eq. (5)",
    "control.a_xy": "sigma_a horizontal bound",
    "control.a_z": "sigma_a vertical bound",
    "control.b_xy": "sigma_b horizontal bound (m/s)",
    "control.b_z": "sigma_b vertical bound (m/s)",
    "control.velocity_filter_tau_s": "low-pass time constant of the mocap velocity estimate",
    "control.takeoff_rate_m_s": "rate of the take-off reference ramp",
    "control.landing_rate_m_s": "rate of the landing reference ramp",
    "control.idle_thrust_norm": "thrust on the ground (warm-up, touchdown)",
    "mission.autostart": "start by itself once ready (never after coming up passive)",
    "mission.setpoint_warmup_s": "setpoints streamed before switching to offboard",
    "mission.takeoff_tolerance_m": "|z - z_d| that ends the take-off",
    "mission.ground_altitude_m": "height above the take-off ground that counts as touchdown",
    "mission.land_timeout_s": "landing longer than this: failsafe land",
    "mission.disarm_timeout_s": "disarm not confirmed after this: logged, retried",
    "mission.shutdown_timeout_s": "SIGTERM in flight: land within this, else failsafe and exit",
    "mission.arm_retries": "arming attempts",
    "safety.geofence_min_m": "geofence box corner (ENU)",
    "safety.geofence_max_m": "geofence box corner (ENU)",
    "safety.mocap_timeout_s": "own mocap older than this: failsafe",
    "safety.target_timeout_s": "target older than this: hold, face its last position",
    "safety.peer_timeout_s": "peer state older than this: dropped from the planner",
    "safety.peer_forget_s": "how long a lost peer's last position stays an obstacle",
    "safety.max_tilt_deg": "tilt bound (gain check, and the last gate before sending)",
    "safety.failsafe": "what the autopilot is told after offboard is stopped",
    "safety.loop_budget_s": "largest control-loop gap before the failsafe",
    "state.publish_rate_hz": "VehicleState rate on flightd/<id>/state",
    "log.dir": "directory of the MCAP flight logs",
    "log.level": "logging level",
    "log.flight_log": "write an MCAP flight log per run",
}


def _apply_docs(schema: dict, prefix: str = "") -> None:
    import dataclasses

    for k, v in schema.items():
        if isinstance(v, dict):
            _apply_docs(v, prefix + k + ".")
        elif not v.doc and prefix + k in _DOCS:
            schema[k] = dataclasses.replace(v, doc=_DOCS[prefix + k])


_apply_docs(SCHEMA)
_KNOWN_TOP = set(SCHEMA)


# ---------------------------------------------------------------------------------------------
# Typed result
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArduPilotConfig:
    """ArduPilot specifics. ``guid_options_thrust``: GUID_OPTIONS bit 3 (thrust is thrust)."""

    guided_mode: str = "guided"
    guid_options_thrust: bool = False
    climb_rate_max_m_s: float = 2.5


@dataclass(frozen=True)
class ZenohSettings:
    """Session settings handed to :func:`flightd.io.bus.zenoh_config`."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool = False
    config_file: str | None = None


@dataclass(frozen=True)
class FormationConfig:
    """Formation: ``slots`` vehicles on a circle of ``target_distance_m``; own ``slot``."""

    slots: int = 1
    slot: int = 0
    target_distance_m: float = 1.5
    circling_rate_rad_s: float = 0.3
    direction: str = "ccw"
    altitude_m: float = 1.5

    @property
    def signed_circling_rate_rad_s(self) -> float:
        """Counter-clockwise (seen from above, ENU) is positive."""
        return self.circling_rate_rad_s if self.direction == "ccw" else -self.circling_rate_rad_s


@dataclass(frozen=True)
class PlannerConfig:
    rate_hz: float = 20.0
    safety_distance_m: float = 1.0
    rho: float = 1.0
    gamma: float = 0.2
    tie_break: float = 0.1
    max_speed_m_s: float = 0.5
    particles: int = 40
    iterations: int = 30
    inertia: float = 0.7
    cognitive: float = 1.5
    social: float = 1.5
    seed: int = 0
    collision_margin_m: float = 0.1
    collision_weight: float = 10.0
    target_feedforward: bool = True
    own_position: str = "reference"
    reanchor_distance_m: float = 0.3


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 100.0
    gains: PositionGains = field(default_factory=PositionGains)
    velocity_filter_tau_s: float = 0.04
    takeoff_rate_m_s: float = 0.5
    landing_rate_m_s: float = 0.4
    idle_thrust_norm: float = 0.05
    realtime_priority: int = 0
    trigger: str = "timer"
    mocap_window_s: float = 0.0015
    mocap_hold_s: float = 0.001


@dataclass(frozen=True)
class MissionConfig:
    autostart: bool = False
    setpoint_warmup_s: float = 1.2
    takeoff_tolerance_m: float = 0.1
    ground_altitude_m: float = 0.15
    land_timeout_s: float = 30.0
    disarm_timeout_s: float = 10.0
    shutdown_timeout_s: float = 40.0
    arm_retries: int = 3


@dataclass(frozen=True)
class SafetyConfig:
    geofence_min_m: np.ndarray = field(default_factory=lambda: np.array([-10.0, -10.0, -0.5]))
    geofence_max_m: np.ndarray = field(default_factory=lambda: np.array([10.0, 10.0, 5.0]))
    mocap_timeout_s: float = 0.3
    target_timeout_s: float = 0.5
    peer_timeout_s: float = 1.0
    peer_forget_s: float = 10.0
    max_tilt_deg: float = 35.0
    failsafe: str = "land"
    loop_budget_s: float = 0.1


@dataclass(frozen=True)
class VehicleConfig:
    """A validated vehicle configuration (every field checked, defaults filled in)."""

    path: str
    vehicle_id: int
    autopilot: str
    mavlink_url: str
    connect_timeout_s: float
    mass_kg: float
    max_thrust_n: float
    hover_thrust_norm: float
    ardupilot: ArduPilotConfig
    zenoh: ZenohSettings
    mocap_self_key: str
    mocap_target_key: str
    mocap_forward: bool
    mocap_forward_rate_hz: float
    peers: tuple[int, ...]
    formation: FormationConfig
    planner: PlannerConfig
    control: ControlConfig
    mission: MissionConfig
    safety: SafetyConfig
    state_publish_rate_hz: float
    log_dir: str
    log_level: str
    flight_log: bool
    allow_stall: bool
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def body(self) -> str:
        return f"uav{self.vehicle_id}"

    @property
    def mavlink_port(self) -> int | None:
        return _url_port(self.mavlink_url)


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


class _Problems:
    def __init__(self, file: str):
        self.file = file
        self.items: list[tuple[str, str, str]] = []

    def add(self, key_path: str, reason: str, file: str | None = None):
        self.items.append((file or self.file, key_path, reason))


def _read_yaml(path: str, probs: _Problems, key_path: str = "") -> dict | None:
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        probs.add(key_path or "(file)", f"file not found: {path}")
        return None
    except OSError as exc:
        probs.add(key_path or "(file)", f"cannot read {path}: {exc.strerror or exc}")
        return None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        probs.add(key_path or "(file)", f"not valid YAML{where}: {getattr(exc, 'problem', exc)}", path)
        return None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        probs.add(key_path or "(file)", f"top level must be a mapping, got {type(data).__name__}", path)
        return None
    return data


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _coerce(f: Field, v, key: str, probs: _Problems, file: str):
    """Check one leaf; returns the value or _MISSING after recording a problem."""

    def bad(reason):
        probs.add(key, reason, file)
        return _MISSING

    k = f.kind
    if k == "bool":
        if not isinstance(v, bool):
            return bad(f"expected true or false, got {v!r}")
        return v
    if k in ("str", "str_or_null"):
        if v is None and k == "str_or_null":
            return None
        if not isinstance(v, str):
            return bad(f"expected a string, got {type(v).__name__} {v!r}")
        if f.choices and v not in f.choices:
            return bad(f"must be one of {', '.join(f.choices)} (got {v!r})")
        return v
    if k == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            return bad(f"expected an integer, got {type(v).__name__} {v!r}")
        return _range(f, v, key, probs, file)
    if k == "float":
        if not _is_number(v):
            return bad(f"expected a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(v):
            return bad(f"must be finite (got {v})")
        return _range(f, float(v), key, probs, file)
    if k in ("vec3", "float_or_vec3"):
        if k == "float_or_vec3" and _is_number(v):
            v = [v, v, v]
        if not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v):
            return bad(f"expected a list of 3 numbers [x, y, z], got {v!r}")
        if not all(math.isfinite(x) for x in v):
            return bad(f"must be finite (got {v})")
        return [float(x) for x in v]
    if k == "list_str":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            return bad(f"expected a list of strings, got {v!r}")
        return list(v)
    if k == "list_int":
        if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            return bad(f"expected a list of integers, got {v!r}")
        return list(v)
    raise AssertionError(f"unknown field kind {k}")


def _range(f: Field, v, key, probs, file):
    if f.lo is not None and (v <= f.lo if f.lo_open else v < f.lo):
        probs.add(key, f"must be {'>' if f.lo_open else '>='} {f.lo:g} (got {v:g})", file)
        return _MISSING
    if f.hi is not None and v > f.hi:
        probs.add(key, f"must be <= {f.hi:g} (got {v:g})", file)
        return _MISSING
    return v


def _walk(schema: dict, data: dict, prefix: str, probs: _Problems, origin: dict) -> dict:
    """Validate ``data`` against ``schema``; returns a dict with defaults filled in."""
    out: dict = {}
    for key in data:
        if key not in schema:
            path = f"{prefix}{key}"
            close = difflib.get_close_matches(str(key), list(schema), n=1)
            hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
            probs.add(path, f"unknown key{hint}", origin.get(path, probs.file))
    for key, spec in schema.items():
        path = f"{prefix}{key}"
        file = origin.get(path, probs.file)
        if isinstance(spec, dict):
            sub = data.get(key, {})
            if sub is None:
                sub = {}
            if not isinstance(sub, dict):
                probs.add(path, f"expected a mapping (section), got {type(sub).__name__}", file)
                sub = {}
            out[key] = _walk(spec, sub, path + ".", probs, origin)
            continue
        if key in data:
            val = _coerce(spec, data[key], path, probs, file)
        elif spec.default is _MISSING:
            probs.add(path, "required key is missing", file)
            val = _MISSING
        else:
            val = copy.deepcopy(spec.default)
        out[key] = val
    return out


def _origins(data: dict, file: str, prefix: str = "", out: dict | None = None) -> dict:
    """Which file each key path came from (for messages after an include merge)."""
    out = {} if out is None else out
    for k, v in data.items():
        path = f"{prefix}{k}"
        out[path] = file
        if isinstance(v, dict):
            _origins(v, file, path + ".", out)
    return out


_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(.+)$")
_URL_RE = re.compile(r"^(udpin|udpout|tcpin|tcpout|udp|tcp|serial)://(.*)$")


def _url_port(url: str) -> int | None:
    m = _URL_RE.match(url)
    if not m or m.group(1) == "serial":
        return None
    hostport = m.group(2)
    if ":" not in hostport:
        return None
    try:
        return int(hostport.rsplit(":", 1)[1])
    except ValueError:
        return None


def _endpoint_port(ep: str) -> int | None:
    m = _ENDPOINT_RE.match(ep)
    if not m or ":" not in m.group(2):
        return None
    try:
        return int(m.group(2).rsplit(":", 1)[1].split("#", 1)[0])
    except ValueError:
        return None


def _check_mavlink_url(url: str, probs: _Problems, file: str):
    key = "vehicle.mavlink_url"
    m = _URL_RE.match(url)
    if not m:
        probs.add(
            key,
            f"not a MAVSDK URL (udpin://HOST:PORT, udpout://, tcpin://, tcpout://, serial://): {url!r}",
            file,
        )
        return
    if m.group(1) == "serial":
        if not m.group(2):
            probs.add(key, "serial URL needs a device path", file)
        return
    hostport = m.group(2)
    host, _, port = hostport.rpartition(":")
    if not host:
        probs.add(key, f"a host is required (MAVSDK rejects {m.group(1)}://:PORT): {url!r}", file)
    elif host == "localhost":
        probs.add(key, "use 127.0.0.1, MAVSDK does not resolve 'localhost'", file)
    if not port.isdigit() or not 0 < int(port) < 65536:
        probs.add(key, f"port must be 1..65535 (got {port!r})", file)


def _check_endpoints(eps: list[str], key: str, probs: _Problems, file: str):
    for i, ep in enumerate(eps):
        if not _ENDPOINT_RE.match(ep):
            probs.add(f"{key}[{i}]", f"not a Zenoh endpoint like tcp/127.0.0.1:7447 (got {ep!r})", file)
            continue
        port = _endpoint_port(ep)
        if port is not None and not 0 < port < 65536:
            probs.add(f"{key}[{i}]", f"port must be 1..65535 (got {port})", file)


def _semantic_checks(v: dict, probs: _Problems, origin: dict, base_dir: str):
    """Checks that need several keys together. Only runs on keys that passed their own checks."""

    def at(path):
        return origin.get(path, probs.file)

    veh, form, ctl, saf, pl = v["vehicle"], v["formation"], v["control"], v["safety"], v["planner"]
    if isinstance(veh["mavlink_url"], str):
        _check_mavlink_url(veh["mavlink_url"], probs, at("vehicle.mavlink_url"))
    for key in ("listen", "connect"):
        if isinstance(v["zenoh"][key], list):
            _check_endpoints(v["zenoh"][key], f"zenoh.{key}", probs, at(f"zenoh.{key}"))
    cf = v["zenoh"]["config_file"]
    if isinstance(cf, str):
        full = cf if os.path.isabs(cf) else os.path.join(base_dir, cf)
        if not os.path.isfile(full):
            probs.add("zenoh.config_file", f"file not found: {cf}", at("zenoh.config_file"))
        else:
            v["zenoh"]["config_file"] = full
    elif v["zenoh"]["mode"] == "peer" and v["zenoh"]["listen"] == [] and v["zenoh"]["connect"] == []:
        if not v["zenoh"]["multicast"]:
            probs.add(
                "zenoh",
                "peer mode with no listen/connect endpoints, no multicast and no config_file "
                "cannot reach anyone",
                at("zenoh"),
            )
    # A port used twice inside one vehicle's own endpoints.
    seen: dict[int, str] = {}
    ports = []
    if isinstance(veh["mavlink_url"], str):
        ports.append(("vehicle.mavlink_url", _url_port(veh["mavlink_url"])))
    if isinstance(v["zenoh"]["listen"], list):
        ports += [(f"zenoh.listen[{i}]", _endpoint_port(e)) for i, e in enumerate(v["zenoh"]["listen"])]
    for key, port in ports:
        if port is None:
            continue
        if port in seen:
            probs.add(key, f"port clash: port {port} is also used by {seen[port]}", at(key))
        else:
            seen[port] = key

    vid = veh["id"]
    peers = v["peers"]
    if isinstance(peers, list):
        for i, p in enumerate(peers):
            if not 1 <= p <= 254:
                probs.add(f"peers[{i}]", f"vehicle id must be 1..254 (got {p})", at("peers"))
            if p == vid:
                probs.add(f"peers[{i}]", f"a vehicle cannot be its own peer (id {p})", at("peers"))
        dup = {p for p in peers if peers.count(p) > 1}
        if dup:
            probs.add("peers", f"duplicate peer ids {sorted(dup)}", at("peers"))
    if _ok(form["slots"], form["slot"]):
        if form["slot"] >= form["slots"]:
            probs.add(
                "formation.slot",
                f"slot {form['slot']} outside 0..{form['slots'] - 1} (formation.slots = {form['slots']})",
                at("formation.slot"),
            )
        if isinstance(peers, list) and form["slots"] != 1 + len(peers):
            probs.add(
                "formation.slots",
                f"{form['slots']} slots but 1 + {len(peers)} peers = {1 + len(peers)} vehicles",
                at("formation.slots"),
            )

    # Controller gain conditions (eq. 5 and the vehicle's needs).
    gkeys = ("k_t", "k_a", "k_b", "a_xy", "a_z", "b_xy", "b_z")
    if _ok(*(ctl[k] for k in gkeys), veh["mass_kg"], veh["max_thrust_n"], saf["max_tilt_deg"]):
        gains = PositionGains(**{k: ctl[k] for k in gkeys})
        for msg in position_gain_violations(
            gains, mass_kg=veh["mass_kg"], max_thrust_n=veh["max_thrust_n"], max_tilt_deg=saf["max_tilt_deg"]
        ):
            probs.add("control", f"gain condition violated: {msg}", at("control"))
        ctl["_gains"] = gains
        if _ok(pl["max_speed_m_s"]) and gains.cruise_speed_xy_m_s < pl["max_speed_m_s"]:
            probs.add(
                "planner.max_speed_m_s",
                f"planner max speed {pl['max_speed_m_s']:g} m/s exceeds the controller's cruise speed "
                f"k_b b_xy / k_a = {gains.cruise_speed_xy_m_s:g} m/s: the reference would run away",
                at("planner.max_speed_m_s"),
            )
    if _ok(veh["hover_thrust_norm"], veh["mass_kg"], veh["max_thrust_n"]):
        implied = veh["mass_kg"] * 9.80665 / veh["max_thrust_n"]
        if implied >= 1.0:
            probs.add(
                "vehicle.max_thrust_n",
                f"max thrust {veh['max_thrust_n']:g} N cannot lift {veh['mass_kg']:g} kg",
                at("vehicle.max_thrust_n"),
            )

    # Rates: the planner cannot run faster than the control loop.
    if _ok(ctl["rate_hz"], pl["rate_hz"]) and pl["rate_hz"] > ctl["rate_hz"]:
        probs.add(
            "planner.rate_hz",
            f"planner rate {pl['rate_hz']:g} Hz above control rate {ctl['rate_hz']:g} Hz",
            at("planner.rate_hz"),
        )
    if ctl["trigger"] == "mocap" and _ok(ctl["rate_hz"], ctl["mocap_window_ms"]):
        # the schedule's own check (windows of neighbouring ticks must stay well apart)
        try:
            MocapLockedSchedule(1.0 / ctl["rate_hz"], ctl["mocap_window_ms"] / 1000.0)
        except ValueError as exc:
            probs.add("control.mocap_window_ms", str(exc), at("control.mocap_window_ms"))
        else:
            if _ok(ctl["mocap_hold_ms"]):
                try:
                    MocapLockedSchedule(
                        1.0 / ctl["rate_hz"],
                        ctl["mocap_window_ms"] / 1000.0,
                        hold_s=ctl["mocap_hold_ms"] / 1000.0,
                    )
                except ValueError as exc:
                    probs.add(
                        "control.mocap_hold_ms",
                        f"{exc} (control.mocap_window_ms)",
                        at("control.mocap_hold_ms"),
                    )
    if _ok(ctl["rate_hz"], saf["loop_budget_s"]) and saf["loop_budget_s"] < 2.0 / ctl["rate_hz"]:
        probs.add(
            "safety.loop_budget_s",
            f"budget {saf['loop_budget_s']:g} s is below two control periods ({2.0 / ctl['rate_hz']:g} s)",
            at("safety.loop_budget_s"),
        )

    # Geofence box and what must fit in it.
    lo, hi = saf["geofence_min_m"], saf["geofence_max_m"]
    if _ok(lo, hi):
        for i, axis in enumerate("xyz"):
            if not lo[i] < hi[i]:
                probs.add(
                    "safety.geofence_max_m",
                    f"{axis}: max {hi[i]:g} must be above min {lo[i]:g}",
                    at("safety.geofence_max_m"),
                )
        if _ok(form["altitude_m"]) and not lo[2] < form["altitude_m"] < hi[2]:
            probs.add(
                "formation.altitude_m",
                f"altitude {form['altitude_m']:g} m outside the geofence z range {lo[2]:g}..{hi[2]:g} m",
                at("formation.altitude_m"),
            )
    if _ok(form["target_distance_m"], pl["safety_distance_m"], form["slots"]) and form["slots"] >= 2:
        spacing = 2 * form["target_distance_m"] * math.sin(math.pi / form["slots"])
        if spacing <= pl["safety_distance_m"]:
            probs.add(
                "planner.safety_distance_m",
                f"neighbour spacing 2 r sin(pi/n) = {spacing:.3f} m on the formation circle is not "
                f"above the safety distance {pl['safety_distance_m']:g} m",
                at("planner.safety_distance_m"),
            )
    if _ok(saf["mocap_timeout_s"], ctl["rate_hz"]) and saf["mocap_timeout_s"] < 2.0 / ctl["rate_hz"]:
        probs.add(
            "safety.mocap_timeout_s", "timeout shorter than two control periods", at("safety.mocap_timeout_s")
        )

    # Planner's own parameter conditions, when the planner module provides them.
    try:
        from flightd.planning.surround import PlannerParams, planner_param_violations
    except ImportError:  # the planner lands separately; its checks then run at start-up
        PlannerParams = None
    if PlannerParams is not None and all(_ok(x) for x in pl.values()) and _ok(*form.values()):
        try:
            params = make_planner_params_from(pl, form)
            for msg in planner_param_violations(params):
                probs.add("planner", f"planner condition violated: {msg}", at("planner"))
        except (TypeError, ValueError) as exc:
            probs.add("planner", f"planner parameters rejected: {exc}", at("planner"))


def _ok(*vals) -> bool:
    return all(x is not _MISSING for x in vals)


def make_planner_params_from(pl: dict, form: dict):
    """PlannerParams from the validated ``planner`` and ``formation`` sections (dicts)."""
    from flightd.planning.surround import PlannerParams

    kwargs = dict(
        target_distance_m=form["target_distance_m"],
        altitude_m=form["altitude_m"],
        circling_rate_rad_s=form["circling_rate_rad_s"]
        if form["direction"] == "ccw"
        else -form["circling_rate_rad_s"],
        safety_distance_m=pl["safety_distance_m"],
        rho=pl["rho"],
        gamma=pl["gamma"],
        tie_break=pl["tie_break"],
        period_s=1.0 / pl["rate_hz"],
        max_speed_m_s=pl["max_speed_m_s"],
        particles=pl["particles"],
        iterations=pl["iterations"],
        inertia=pl["inertia"],
        cognitive=pl["cognitive"],
        social=pl["social"],
        seed=pl["seed"],
        collision_margin_m=pl["collision_margin_m"],
        collision_weight=pl["collision_weight"],
        target_feedforward=pl["target_feedforward"],
        # The planner plans from its last reference on this leash (0 = the paper's eq. 25).
        reference_leash_m=pl["reanchor_distance_m"] if pl["own_position"] == "reference" else 0.0,
    )
    import dataclasses

    names = {f.name for f in dataclasses.fields(PlannerParams)}
    return PlannerParams(**{k: val for k, val in kwargs.items() if k in names})


def make_planner_params(cfg: VehicleConfig):
    """PlannerParams for this vehicle's planner."""
    return make_planner_params_from(cfg.planner.__dict__, cfg.formation.__dict__)


def _load_merged(path: str, probs: _Problems) -> tuple[dict | None, dict]:
    data = _read_yaml(path, probs)
    if data is None:
        return None, {}
    origin = _origins(data, path)
    inc = data.get("include")
    if inc is None:
        return data, origin
    if not isinstance(inc, str):
        probs.add("include", f"expected a file name, got {type(inc).__name__} {inc!r}")
        return data, origin
    full = inc if os.path.isabs(inc) else os.path.join(os.path.dirname(os.path.abspath(path)), inc)
    fleet = _read_yaml(full, probs, "include")
    if fleet is None:
        return data, origin
    if "include" in fleet:
        probs.add("include", "a fleet file may not include another file", full)
        fleet = {k: x for k, x in fleet.items() if k != "include"}
    if "vehicle" in fleet and isinstance(fleet["vehicle"], dict) and "id" in fleet["vehicle"]:
        probs.add("vehicle.id", "belongs in the vehicle file, not the shared fleet file", full)
    merged = _deep_merge(fleet, data)
    forigin = _origins(fleet, full)
    forigin.update(origin)
    return merged, forigin


def validate(path: str) -> tuple[VehicleConfig | None, list[tuple[str, str, str]]]:
    """Load and validate one vehicle file. Returns (config or None, problems)."""
    probs = _Problems(path)
    data, origin = _load_merged(path, probs)
    if data is None:
        return None, probs.items
    v = _walk(SCHEMA, data, "", probs, origin)
    _semantic_checks(v, probs, origin, os.path.dirname(os.path.abspath(path)))
    if probs.items:
        return None, probs.items
    return _build(path, v, data), []


def _build(path: str, v: dict, raw: dict) -> VehicleConfig:
    veh, z, mc, ctl, saf = v["vehicle"], v["zenoh"], v["mocap"], v["control"], v["safety"]
    vid = veh["id"]
    return VehicleConfig(
        path=path,
        vehicle_id=vid,
        autopilot=veh["autopilot"],
        mavlink_url=veh["mavlink_url"],
        connect_timeout_s=veh["connect_timeout_s"],
        mass_kg=veh["mass_kg"],
        max_thrust_n=veh["max_thrust_n"],
        hover_thrust_norm=veh["hover_thrust_norm"],
        ardupilot=ArduPilotConfig(**veh["ardupilot"]),
        zenoh=ZenohSettings(
            z["mode"], tuple(z["listen"]), tuple(z["connect"]), z["multicast"], z["config_file"]
        ),
        mocap_self_key=mc["self_key"] or f"mocap/uav{vid}/pose",
        mocap_target_key=mc["target_key"],
        mocap_forward=mc["forward"],
        mocap_forward_rate_hz=mc["forward_rate_hz"],
        peers=tuple(v["peers"]),
        formation=FormationConfig(**v["formation"]),
        planner=PlannerConfig(**v["planner"]),
        control=ControlConfig(
            rate_hz=ctl["rate_hz"],
            gains=ctl["_gains"],
            velocity_filter_tau_s=ctl["velocity_filter_tau_s"],
            takeoff_rate_m_s=ctl["takeoff_rate_m_s"],
            landing_rate_m_s=ctl["landing_rate_m_s"],
            idle_thrust_norm=ctl["idle_thrust_norm"],
            realtime_priority=ctl["realtime_priority"],
            trigger=ctl["trigger"],
            mocap_window_s=ctl["mocap_window_ms"] / 1000.0,
            mocap_hold_s=ctl["mocap_hold_ms"] / 1000.0,
        ),
        mission=MissionConfig(**v["mission"]),
        safety=SafetyConfig(
            geofence_min_m=np.array(saf["geofence_min_m"]),
            geofence_max_m=np.array(saf["geofence_max_m"]),
            mocap_timeout_s=saf["mocap_timeout_s"],
            target_timeout_s=saf["target_timeout_s"],
            peer_timeout_s=saf["peer_timeout_s"],
            peer_forget_s=saf["peer_forget_s"],
            max_tilt_deg=saf["max_tilt_deg"],
            failsafe=saf["failsafe"],
            loop_budget_s=saf["loop_budget_s"],
        ),
        state_publish_rate_hz=v["state"]["publish_rate_hz"],
        log_dir=v["log"]["dir"],
        log_level=v["log"]["level"],
        flight_log=v["log"]["flight_log"],
        allow_stall=v["debug"]["allow_stall"],
        raw=raw,
    )


def load_vehicle_config(path: str) -> VehicleConfig:
    """Load and validate; raises :class:`ConfigError` listing every problem."""
    cfg, problems = validate(path)
    if problems:
        raise ConfigError(problems)
    assert cfg is not None
    return cfg


def check_files(paths: list[str]) -> tuple[list[VehicleConfig], list[tuple[str, str, str]]]:
    """Validate each file, then the fleet they form together.

    Cross-file problems: the same vehicle id twice, the same formation slot twice, and a
    MAVLink or Zenoh listen port used by two vehicles (``port clash``).
    """
    configs: list[VehicleConfig] = []
    problems: list[tuple[str, str, str]] = []
    for p in paths:
        cfg, probs = validate(p)
        problems += probs
        if cfg is not None:
            configs.append(cfg)
    ids: dict[int, str] = {}
    slots: dict[int, str] = {}
    ports: dict[int, tuple[str, str]] = {}
    for cfg in configs:
        if cfg.vehicle_id in ids:
            problems.append(
                (
                    cfg.path,
                    "vehicle.id",
                    f"duplicate vehicle id {cfg.vehicle_id} (also in {ids[cfg.vehicle_id]})",
                )
            )
        else:
            ids[cfg.vehicle_id] = cfg.path
        if cfg.formation.slot in slots:
            problems.append(
                (
                    cfg.path,
                    "formation.slot",
                    f"duplicate slot {cfg.formation.slot} (also in {slots[cfg.formation.slot]})",
                )
            )
        else:
            slots[cfg.formation.slot] = cfg.path
        own = [("vehicle.mavlink_url", cfg.mavlink_port)]
        own += [(f"zenoh.listen[{i}]", _endpoint_port(e)) for i, e in enumerate(cfg.zenoh.listen)]
        for key, port in own:
            if port is None:
                continue
            if port in ports:
                ofile, okey = ports[port]
                problems.append((cfg.path, key, f"port clash: port {port} is also used by {okey} in {ofile}"))
            else:
                ports[port] = (cfg.path, key)
    if len(configs) > 1:
        for cfg in configs:
            others = {c.vehicle_id for c in configs if c is not cfg}
            missing = others - set(cfg.peers)
            if missing:
                problems.append(
                    (
                        cfg.path,
                        "peers",
                        f"vehicles {sorted(missing)} checked together with this one are not listed as peers",
                    )
                )
    return configs, problems


def format_problem(problem: tuple[str, str, str]) -> str:
    """``FILE: KEY.PATH: reason`` (one line)."""
    f, k, r = problem
    return f"{f}: {k}: {r}"
