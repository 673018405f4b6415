"""SIM.yaml: the simulator's configuration, parsed and checked in one place.

Every problem is collected and reported together as :class:`flightd.errors.ConfigError`, each
naming the key path (``vehicles[1].mavlink_port``) and what is wrong. Unknown keys are errors
(a typo must not silently fall back to a default).

Frames and units: positions ENU metres; ``yaw_enu_deg`` is the ENU heading (0 = facing east,
90 = facing north, counter-clockwise); rates in Hz; times in seconds.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flightd.errors import ConfigError
from sim.airframe import PRESETS, Airframe
from sim.autopilot.params import params_for
from sim.autopilot.telemetry import STREAM_IDS
from sim.plant import INNER_LOOPS

#: MAVLink messages the vehicle streams, with default rates [Hz] (PX4-like onboard link).
DEFAULT_TELEMETRY_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 2.0,
    "EXTENDED_SYS_STATE": 2.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE": 50.0,
    "GLOBAL_POSITION_INT": 10.0,
    "HOME_POSITION": 0.2,
}

#: PX4's onboard stream set (``mavlink start -m onboard``, ``configure_streams_to_default`` in
#: mavlink_main.cpp): the messages a multicopter with no camera, rangefinder, flow sensor or RC
#: publishes, at their rates [Hz]. PX4's TIMESYNC and PING, which MAVSDK answers, are left out.
PX4_ONBOARD_TELEMETRY_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "HIGHRES_IMU": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "ALTITUDE": 10.0,
    "ATTITUDE_TARGET": 10.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
    "VFR_HUD": 10.0,
    "WIND_COV": 10.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ESTIMATOR_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "UTM_GLOBAL_POSITION": 1.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
}

#: ``telemetry_preset``: a vehicle's boot stream rates before its ``telemetry_hz`` entries (a
#: stream a preset does not name is off until a client asks for it). "default": the eight
#: streams the daemon's tests have always used; "px4-onboard": PX4's whole onboard set.
TELEMETRY_PRESETS: dict[str, dict[str, float]] = {
    "default": DEFAULT_TELEMETRY_HZ,
    "px4-onboard": PX4_ONBOARD_TELEMETRY_HZ,
}

FLAVOURS = ("px4", "ardupilot")
ESTIMATES = ("truth", "vision")
PX4_FIRST_PORT = 14540
#: PX4 SITL binds its onboard link locally at 14580+i and sends to 14540+i.
PX4_FIRST_LOCAL_PORT = 14580


@dataclass
class VehicleConfig:
    """One simulated vehicle. ``index`` is 0-based; ``sysid`` defaults to index + 1."""

    index: int
    sysid: int
    flavour: str = "px4"
    start_enu_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_enu_deg: float = 90.0
    start_roll_deg: float = 0.0
    mavlink_port: int = PX4_FIRST_PORT
    mavlink_local_port: int = PX4_FIRST_LOCAL_PORT
    estimate: str = "truth"
    #: the inner loop flown: the flavour's own ("px4" / "ardupilot": its attitude and rate
    #: controllers, mixer, lagging motors, drag; the default of a configured vehicle) or "paper"
    #: (eq. 16, instant linear thrust, for the paper's own experiments)
    inner_loop: str = "px4"
    airframe: Airframe = PRESETS["paper"]
    params: dict[str, float] = field(default_factory=dict)
    #: the boot rates' preset (:data:`TELEMETRY_PRESETS`), before ``telemetry_hz``
    telemetry_preset: str = "default"
    telemetry_hz: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_TELEMETRY_HZ))

    @property
    def mavsdk_url(self) -> str:
        """What a MAVSDK client passes to ``add_any_connection``."""
        return f"udpin://127.0.0.1:{self.mavlink_port}"

    @property
    def body(self) -> str:
        """Mocap body name."""
        return f"uav{self.sysid}"


@dataclass
class FreezeWindow:
    """Mocap stops publishing ``body`` (None = every body) during [t_s, t_s + duration_s)."""

    t_s: float
    duration_s: float
    body: str | None = None


#: ``mocap.preset``: default values of the mocap model's keys (any key given explicitly wins).
#: "ideal" (the default): exact poses, no latency. "realistic": a camera system on a lab network,
#: 10 ms from exposure to the Zenoh sample plus up to 2 ms of jitter, 0.5 mm and 0.1° of noise
#: per axis (1 sigma), 1 % of the frames lost.
MOCAP_PRESETS: dict[str, dict[str, float]] = {
    "ideal": {
        "latency_s": 0.0,
        "latency_jitter_s": 0.0,
        "position_noise_std_m": 0.0,
        "attitude_noise_std_rad": 0.0,
        "drop_fraction": 0.0,
    },
    "realistic": {
        "latency_s": 0.010,
        "latency_jitter_s": 0.002,
        "position_noise_std_m": 0.0005,
        "attitude_noise_std_rad": math.radians(0.1),
        "drop_fraction": 0.01,
    },
}

#: what a scheduled mocap fault does to its body's frames (docs/simulator.md)
MOCAP_FAULT_KINDS = ("freeze", "freeze_stamp", "jump", "spike", "latency", "drop", "loss")


@dataclass
class MocapFault:
    """One scheduled fault of the mocap system on ``body`` (None = every body), from sim time
    ``at_s`` for ``duration_s`` (inf: to the end; a ``spike`` is the one frame at ``at_s``).

    ``freeze``: the pose of the first frame repeated, bit-identical, with fresh stamps;
    ``freeze_stamp``: that whole sample repeated (the same stamp too); ``jump``: every pose
    offset by ``offset_m`` (ENU, m; the body re-identified); ``spike``: one frame offset by
    ``offset_m``; ``latency``: each sample published ``latency_s`` later than it would be;
    ``drop``: each frame lost with probability ``fraction``; ``loss``: nothing published."""

    kind: str
    at_s: float
    duration_s: float = math.inf
    body: str | None = None
    offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    latency_s: float = 0.0
    fraction: float = 0.0

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s


@dataclass
class MocapConfig:
    enabled: bool = True
    rate_hz: float = 120.0
    position_noise_std_m: float = 0.0
    attitude_noise_std_rad: float = 0.0
    latency_s: float = 0.0
    latency_jitter_s: float = 0.0
    drop_fraction: float = 0.0
    freezes: list[FreezeWindow] = field(default_factory=list)
    faults: list[MocapFault] = field(default_factory=list)
    key: str = "mocap/{body}/pose"
    frame_id: str = "world"
    include_target: bool = True

    def key_for(self, body: str) -> str:
        return self.key.format(body=body)


@dataclass
class ZenohConfig:
    enabled: bool = True
    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = field(default_factory=list)
    multicast: bool = False
    #: Zenoh JSON5 file loaded first (TLS, e.g. the mocap host's identity on the secure fleet
    #: network: docs/security.md); relative to the YAML file; mode/listen/connect still apply
    config_file: str | None = None


@dataclass
class StatusConfig:
    """Zenoh status publication (JSON) and the per-vehicle command key (``{sysid}`` filled in)."""

    key: str = "sim/status"
    rate_hz: float = 2.0
    cmd_key: str = "sim/{sysid}/cmd"
    print_period_s: float = 5.0


@dataclass
class TruthCsvConfig:
    path: str | None = None
    rate_hz: float = 100.0


@dataclass
class HomeConfig:
    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


#: SCHED_FIFO priority a ``flightd sim`` run and the test stack give the simulator: above any
#: shipped daemon's ``control.realtime_priority`` (configs/fleet-sim.yaml: 20), because the
#: mocap system and the autopilots it stands for run on their own hardware in the field
SIM_REALTIME_PRIORITY = 30
#: ``control.realtime_priority`` a ``flightd sim`` run and the test stack give the daemons, as
#: configs/fleet-sim.yaml and the systemd unit do on a vehicle (a scenario's ``fleet:`` or a
#: test may set another; refused, a daemon warns and runs at normal priority)
DAEMON_REALTIME_PRIORITY = 20


@dataclass
class SimConfig:
    vehicles: list[VehicleConfig]
    physics_hz: float = 500.0
    max_lag_s: float = 0.25
    steps_per_wake: int = 2
    #: SCHED_FIFO priority of the whole simulator process (0 = normal priority)
    realtime_priority: int = 0
    seed: int = 0
    mocap: MocapConfig = field(default_factory=MocapConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    truth_csv: TruthCsvConfig = field(default_factory=TruthCsvConfig)
    home: HomeConfig = field(default_factory=HomeConfig)
    target: dict = field(default_factory=lambda: {"kind": "static", "position_m": [0.0, 0.0, 0.0]})
    disturbances: list = field(default_factory=list)
    source: str = "<defaults>"


class _Checker:
    """Collects (file, key, reason) problems while reading a nested dict."""

    def __init__(self, source: str):
        self.source = source
        self.problems: list[tuple[str, str, str]] = []

    def bad(self, key: str, reason: str) -> None:
        self.problems.append((self.source, key, reason))

    def mapping(self, raw: Any, key: str, allowed: set[str]) -> dict:
        if raw is None:
            return {}
        if not isinstance(raw, dict):
            self.bad(key, f"must be a mapping, got {type(raw).__name__}")
            return {}
        for k in raw:
            if k not in allowed:
                self.bad(
                    f"{key}.{k}" if key else str(k), f"unknown key (allowed: {', '.join(sorted(allowed))})"
                )
        return raw

    def number(
        self,
        d: dict,
        key: str,
        path: str,
        default: float,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        if key not in d:
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.bad(path, f"must be a number, got {v!r}")
            return default
        v = float(v)
        if not math.isfinite(v):
            self.bad(path, f"must be finite, got {v!r}")
            return default
        if lo is not None and (v <= lo if lo_open else v < lo):
            self.bad(path, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
            return default
        if hi is not None and v > hi:
            self.bad(path, f"must be <= {hi:g}, got {v:g}")
            return default
        return v

    def integer(self, d: dict, key: str, path: str, default: int, lo: int, hi: int) -> int:
        if key not in d:
            return default
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int):
            self.bad(path, f"must be an integer, got {v!r}")
            return default
        if not lo <= v <= hi:
            self.bad(path, f"must be in [{lo}, {hi}], got {v}")
            return default
        return v

    def boolean(self, d: dict, key: str, path: str, default: bool) -> bool:
        if key not in d:
            return default
        v = d[key]
        if not isinstance(v, bool):
            self.bad(path, f"must be true or false, got {v!r}")
            return default
        return v

    def choice(self, d: dict, key: str, path: str, default: str, options: tuple[str, ...]) -> str:
        if key not in d:
            return default
        v = d[key]
        if v not in options:
            self.bad(path, f"must be one of {', '.join(options)}, got {v!r}")
            return default
        return v

    def string(self, d: dict, key: str, path: str, default: str | None) -> str | None:
        if key not in d or d[key] is None:
            return default
        v = d[key]
        if not isinstance(v, str) or not v:
            self.bad(path, f"must be a non-empty string, got {v!r}")
            return default
        return v

    def vector(self, d: dict, key: str, path: str, default: np.ndarray, n: int = 3) -> np.ndarray:
        if key not in d:
            return default.copy()
        v = d[key]
        if (
            not isinstance(v, list | tuple)
            or len(v) != n
            or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v)
        ):
            self.bad(path, f"must be a list of {n} numbers, got {v!r}")
            return default.copy()
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            self.bad(path, f"must be finite, got {v!r}")
            return default.copy()
        return arr

    def strings(self, d: dict, key: str, path: str, default: list[str]) -> list[str]:
        if key not in d:
            return list(default)
        v = d[key]
        if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
            self.bad(path, f"must be a list of strings, got {v!r}")
            return list(default)
        return list(v)


_TOP_KEYS = {
    "vehicles",
    "vehicle_defaults",
    "steps_per_wake",
    "realtime_priority",
    "physics_hz",
    "max_lag_s",
    "seed",
    "mocap",
    "zenoh",
    "status",
    "truth_csv",
    "home",
    "target",
    "disturbances",
}
_VEHICLE_KEYS = {
    "flavour",
    "sysid",
    "start_enu_m",
    "yaw_enu_deg",
    "start_roll_deg",
    "mavlink_port",
    "mavlink_local_port",
    "estimate",
    "airframe",
    "params",
    "telemetry_hz",
    "telemetry_preset",
    "inner_loop",
}
_AIRFRAME_KEYS = {
    "preset",
    "mass_kg",
    "inertia_kg_m2",
    "max_thrust_n",
    "max_torque_nm",
    "motor_time_constant_s",
    "thrust_curve_fac",
    "rotor_drag_n_s_m",
    "thrust_scale",
    "thrust_sag_per_min",
}


_DEFAULT_KEYS = {"inner_loop", "airframe", "estimate", "telemetry_preset"}


def _with_defaults(d: dict, defaults: dict) -> dict:
    """A vehicle's mapping on top of ``vehicle_defaults`` (airframe keys merged one by one);
    ``inner_loop: own`` becomes the vehicle's flavour."""
    out = {**{k: v for k, v in defaults.items() if k != "airframe"}, **d}
    if isinstance(defaults.get("airframe"), dict) and isinstance(d.get("airframe", {}), dict):
        out["airframe"] = {**defaults["airframe"], **d.get("airframe", {})}
    if out.get("inner_loop") == "own":
        out["inner_loop"] = out.get("flavour", "px4")
    return out


def _vehicle(c: _Checker, raw: Any, i: int, defaults: dict | None = None) -> VehicleConfig:
    p = f"vehicles[{i}]"
    d = c.mapping(raw, p, _VEHICLE_KEYS)
    if defaults:
        d = _with_defaults(d, defaults)
    v = VehicleConfig(
        index=i,
        sysid=i + 1,
        mavlink_port=PX4_FIRST_PORT + i,
        mavlink_local_port=PX4_FIRST_LOCAL_PORT + i,
        start_enu_m=np.array([2.0 * i, 0.0, 0.0]),
    )
    v.flavour = c.choice(d, "flavour", f"{p}.flavour", "px4", FLAVOURS)
    v.sysid = c.integer(d, "sysid", f"{p}.sysid", i + 1, 1, 254)
    v.start_enu_m = c.vector(d, "start_enu_m", f"{p}.start_enu_m", v.start_enu_m)
    if v.start_enu_m[2] < 0:
        c.bad(f"{p}.start_enu_m", f"z (up) must be >= 0 (the ground), got {v.start_enu_m[2]:g}")
    v.yaw_enu_deg = c.number(d, "yaw_enu_deg", f"{p}.yaw_enu_deg", 90.0, -360.0, 360.0)
    v.start_roll_deg = c.number(d, "start_roll_deg", f"{p}.start_roll_deg", 0.0, -180.0, 180.0)
    v.mavlink_port = c.integer(d, "mavlink_port", f"{p}.mavlink_port", v.mavlink_port, 1, 65535)
    v.mavlink_local_port = c.integer(
        d, "mavlink_local_port", f"{p}.mavlink_local_port", v.mavlink_local_port, 0, 65535
    )
    if v.mavlink_local_port == v.mavlink_port:
        c.bad(f"{p}.mavlink_local_port", f"must differ from mavlink_port ({v.mavlink_port})")
    v.estimate = c.choice(d, "estimate", f"{p}.estimate", "truth", ESTIMATES)

    if d.get("inner_loop") == "own":
        d = {**d, "inner_loop": v.flavour}
    v.inner_loop = c.choice(d, "inner_loop", f"{p}.inner_loop", v.flavour, INNER_LOOPS)
    if v.inner_loop not in ("paper", v.flavour):
        c.bad(
            f"{p}.inner_loop",
            f"{v.inner_loop!r} does not fit flavour {v.flavour!r} (use paper or {v.flavour})",
        )
        v.inner_loop = "paper"

    af = c.mapping(d.get("airframe"), f"{p}.airframe", _AIRFRAME_KEYS)
    preset_name = c.choice(af, "preset", f"{p}.airframe.preset", "paper", tuple(PRESETS))
    base = PRESETS[preset_name]
    q = f"{p}.airframe"
    mass = c.number(af, "mass_kg", f"{q}.mass_kg", base.mass_kg, 0.0, 100.0, lo_open=True)
    inertia = c.vector(af, "inertia_kg_m2", f"{q}.inertia_kg_m2", base.inertia_kg_m2)
    if np.any(inertia <= 0):
        c.bad(f"{q}.inertia_kg_m2", f"must be positive, got {inertia.tolist()}")
        inertia = base.inertia_kg_m2
    max_thrust = c.number(af, "max_thrust_n", f"{q}.max_thrust_n", base.max_thrust_n, 0.0, lo_open=True)
    torque = c.vector(af, "max_torque_nm", f"{q}.max_torque_nm", base.max_torque_nm)
    if np.any(torque <= 0):
        c.bad(f"{q}.max_torque_nm", f"must be positive, got {torque.tolist()}")
        torque = base.max_torque_nm
    if max_thrust <= mass * base.gravity_m_s2 * 1.2:
        c.bad(
            f"{q}.max_thrust_n",
            f"{max_thrust:g} N cannot lift {mass:g} kg with margin "
            f"(needs > {mass * base.gravity_m_s2 * 1.2:.2f} N)",
        )
    lag = c.number(
        af, "motor_time_constant_s", f"{q}.motor_time_constant_s", base.motor_time_constant_s, 0.0, 0.5
    )
    curve_fac = c.number(af, "thrust_curve_fac", f"{q}.thrust_curve_fac", base.thrust_curve_fac, 0.0, 1.0)
    drag = c.vector(af, "rotor_drag_n_s_m", f"{q}.rotor_drag_n_s_m", base.rotor_drag_n_s_m)
    if np.any(drag < 0):
        c.bad(f"{q}.rotor_drag_n_s_m", f"must be >= 0, got {drag.tolist()}")
        drag = base.rotor_drag_n_s_m
    scale = c.number(af, "thrust_scale", f"{q}.thrust_scale", base.thrust_scale, 0.5, 1.5)
    sag = c.number(af, "thrust_sag_per_min", f"{q}.thrust_sag_per_min", base.thrust_sag_per_min, 0.0, 0.1)
    v.airframe = Airframe(
        mass_kg=mass,
        inertia_kg_m2=inertia,
        max_thrust_n=max_thrust,
        max_torque_nm=torque,
        motor_time_constant_s=lag,
        thrust_curve_fac=curve_fac,
        rotor_drag_n_s_m=drag,
        thrust_scale=scale,
        thrust_sag_per_min=sag,
    )

    table = params_for(v.flavour, v.inner_loop)
    praw = c.mapping(d.get("params"), f"{p}.params", set(table))
    for name, value in praw.items():
        if name not in table:
            continue
        try:
            v.params[name] = table[name].check(value)
        except ValueError as e:
            c.bad(f"{p}.params.{name}", str(e))

    preset = c.choice(d, "telemetry_preset", f"{p}.telemetry_preset", "default", tuple(TELEMETRY_PRESETS))
    v.telemetry_preset = preset
    base_hz = TELEMETRY_PRESETS[preset]
    v.telemetry_hz = dict(base_hz)
    traw = c.mapping(d.get("telemetry_hz"), f"{p}.telemetry_hz", set(STREAM_IDS))
    for name in traw:
        if name in STREAM_IDS:
            v.telemetry_hz[name] = c.number(
                traw, name, f"{p}.telemetry_hz.{name}", base_hz.get(name, 0.0), 0.0, 500.0
            )
    return v


def parse_config(raw: Any, source: str = "<config>") -> SimConfig:
    """Build a :class:`SimConfig` from a parsed YAML document; raises ConfigError listing all problems."""
    c = _Checker(source)
    top = c.mapping(raw, "", _TOP_KEYS)
    defaults = c.mapping(top.get("vehicle_defaults"), "vehicle_defaults", _DEFAULT_KEYS)
    il = defaults.get("inner_loop", "paper")
    if il not in (*INNER_LOOPS, "own"):
        c.bad("vehicle_defaults.inner_loop", f"must be one of {', '.join((*INNER_LOOPS, 'own'))}, got {il!r}")
        defaults = {k: v for k, v in defaults.items() if k != "inner_loop"}
    tp = defaults.get("telemetry_preset", "default")
    if tp not in tuple(TELEMETRY_PRESETS):  # a tuple: an unhashable value (a list) is an error, not a crash
        c.bad(
            "vehicle_defaults.telemetry_preset", f"must be one of {', '.join(TELEMETRY_PRESETS)}, got {tp!r}"
        )
        defaults = {k: v for k, v in defaults.items() if k != "telemetry_preset"}
    vraw = top.get("vehicles")
    vehicles: list[VehicleConfig] = []
    if vraw is None:
        vehicles = [_vehicle(c, {}, 0, defaults)]
    elif not isinstance(vraw, list) or not vraw:
        c.bad("vehicles", f"must be a non-empty list, got {vraw!r}")
    elif len(vraw) > 64:
        c.bad("vehicles", f"at most 64 vehicles, got {len(vraw)}")
    else:
        vehicles = [_vehicle(c, v, i, defaults) for i, v in enumerate(vraw)]
    seen_ids: dict[int, int] = {}
    seen_ports: dict[int, str] = {}
    for v in vehicles:
        if v.sysid in seen_ids:
            c.bad(f"vehicles[{v.index}].sysid", f"{v.sysid} already used by vehicles[{seen_ids[v.sysid]}]")
        seen_ids[v.sysid] = v.index
        for key in ("mavlink_port", "mavlink_local_port"):
            port = getattr(v, key)
            if port == 0 and key == "mavlink_local_port":
                continue
            if port in seen_ports:
                c.bad(f"vehicles[{v.index}].{key}", f"port {port} already used by {seen_ports[port]}")
            seen_ports[port] = f"vehicles[{v.index}].{key}"

    cfg = SimConfig(vehicles=vehicles, source=source)
    cfg.physics_hz = c.number(top, "physics_hz", "physics_hz", 500.0, 500.0, 5000.0)
    cfg.max_lag_s = c.number(top, "max_lag_s", "max_lag_s", 0.25, 0.01, 10.0)
    cfg.seed = c.integer(top, "seed", "seed", 0, 0, 2**31 - 1)
    cfg.steps_per_wake = c.integer(top, "steps_per_wake", "steps_per_wake", 2, 1, 8)
    cfg.realtime_priority = c.integer(top, "realtime_priority", "realtime_priority", 0, 0, 99)

    m = c.mapping(
        top.get("mocap"),
        "mocap",
        {
            "enabled",
            "rate_hz",
            "position_noise_std_m",
            "attitude_noise_std_rad",
            "preset",
            "latency_s",
            "latency_jitter_s",
            "drop_fraction",
            "freezes",
            "faults",
            "key",
            "frame_id",
            "include_target",
        },
    )
    mc = MocapConfig()
    pre = MOCAP_PRESETS["ideal"]
    if "preset" in m:
        name = m["preset"]
        if not isinstance(name, str) or name not in MOCAP_PRESETS:
            c.bad("mocap.preset", f"must be one of {', '.join(MOCAP_PRESETS)}, got {name!r}")
        else:
            pre = MOCAP_PRESETS[name]
    mc.enabled = c.boolean(m, "enabled", "mocap.enabled", True)
    mc.rate_hz = c.number(m, "rate_hz", "mocap.rate_hz", 120.0, 0.0, 1000.0, lo_open=True)
    if mc.rate_hz > cfg.physics_hz:
        c.bad("mocap.rate_hz", f"{mc.rate_hz:g} Hz exceeds physics_hz {cfg.physics_hz:g}")
    mc.position_noise_std_m = c.number(
        m, "position_noise_std_m", "mocap.position_noise_std_m", pre["position_noise_std_m"], 0.0, 1.0
    )
    mc.attitude_noise_std_rad = c.number(
        m, "attitude_noise_std_rad", "mocap.attitude_noise_std_rad", pre["attitude_noise_std_rad"], 0.0, 0.5
    )
    mc.latency_s = c.number(m, "latency_s", "mocap.latency_s", pre["latency_s"], 0.0, 1.0)
    mc.latency_jitter_s = c.number(
        m, "latency_jitter_s", "mocap.latency_jitter_s", pre["latency_jitter_s"], 0.0, 0.1
    )
    mc.drop_fraction = c.number(m, "drop_fraction", "mocap.drop_fraction", pre["drop_fraction"], 0.0, 1.0)
    mc.key = c.string(m, "key", "mocap.key", mc.key) or mc.key
    if "{body}" not in mc.key:
        c.bad("mocap.key", f"must contain '{{body}}', got {mc.key!r}")
    mc.frame_id = c.string(m, "frame_id", "mocap.frame_id", "world") or "world"
    mc.include_target = c.boolean(m, "include_target", "mocap.include_target", True)
    fr = m.get("freezes", [])
    if not isinstance(fr, list):
        c.bad("mocap.freezes", f"must be a list, got {fr!r}")
        fr = []
    for j, f in enumerate(fr):
        fp = f"mocap.freezes[{j}]"
        fd = c.mapping(f, fp, {"t_s", "duration_s", "body"})
        if "t_s" not in fd or "duration_s" not in fd:
            c.bad(fp, "needs t_s and duration_s")
            continue
        mc.freezes.append(
            FreezeWindow(
                c.number(fd, "t_s", f"{fp}.t_s", 0.0, 0.0),
                c.number(fd, "duration_s", f"{fp}.duration_s", 0.0, 0.0),
                c.string(fd, "body", f"{fp}.body", None),
            )
        )
    mc.faults = _mocap_faults(c, m.get("faults", []))
    bodies = {v.body for v in cfg.vehicles} | {"target"}
    for j, f in enumerate(mc.faults):
        if f.body is not None and f.body not in bodies:
            c.bad(f"mocap.faults[{j}].body", f"no body {f.body!r} (bodies: {', '.join(sorted(bodies))})")
    cfg.mocap = mc

    z = c.mapping(
        top.get("zenoh"), "zenoh", {"enabled", "mode", "listen", "connect", "multicast", "config_file"}
    )
    zc = ZenohConfig()
    zc.enabled = c.boolean(z, "enabled", "zenoh.enabled", True)
    zc.mode = c.choice(z, "mode", "zenoh.mode", "peer", ("peer", "client", "router"))
    zc.listen = c.strings(z, "listen", "zenoh.listen", zc.listen)
    zc.connect = c.strings(z, "connect", "zenoh.connect", [])
    zc.multicast = c.boolean(z, "multicast", "zenoh.multicast", False)
    zc.config_file = c.string(z, "config_file", "zenoh.config_file", None)
    if zc.config_file is not None:
        if not os.path.isabs(zc.config_file) and os.path.isfile(source):
            zc.config_file = os.path.join(os.path.dirname(os.path.abspath(source)), zc.config_file)
        if not os.path.isfile(zc.config_file):
            c.bad("zenoh.config_file", f"file not found: {zc.config_file}")
    for key, eps in (("listen", zc.listen), ("connect", zc.connect)):
        for k, ep in enumerate(eps):
            if "/" not in ep:
                c.bad(f"zenoh.{key}[{k}]", f"must look like tcp/127.0.0.1:7447, got {ep!r}")
    cfg.zenoh = zc

    s = c.mapping(top.get("status"), "status", {"key", "rate_hz", "cmd_key", "print_period_s"})
    sc = StatusConfig()
    sc.key = c.string(s, "key", "status.key", sc.key) or sc.key
    sc.rate_hz = c.number(s, "rate_hz", "status.rate_hz", 2.0, 0.0, 50.0)
    sc.cmd_key = c.string(s, "cmd_key", "status.cmd_key", sc.cmd_key) or sc.cmd_key
    if "{sysid}" not in sc.cmd_key:
        c.bad("status.cmd_key", f"must contain '{{sysid}}', got {sc.cmd_key!r}")
    sc.print_period_s = c.number(s, "print_period_s", "status.print_period_s", 5.0, 0.0, 3600.0)
    cfg.status = sc

    t = c.mapping(top.get("truth_csv"), "truth_csv", {"path", "rate_hz"})
    tc = TruthCsvConfig()
    tc.path = c.string(t, "path", "truth_csv.path", None)
    tc.rate_hz = c.number(t, "rate_hz", "truth_csv.rate_hz", 100.0, 50.0, cfg.physics_hz)
    cfg.truth_csv = tc

    h = c.mapping(top.get("home"), "home", {"lat_deg", "lon_deg", "alt_m"})
    cfg.home = HomeConfig(
        c.number(h, "lat_deg", "home.lat_deg", HomeConfig.lat_deg, -89.0, 89.0),
        c.number(h, "lon_deg", "home.lon_deg", HomeConfig.lon_deg, -180.0, 180.0),
        c.number(h, "alt_m", "home.alt_m", HomeConfig.alt_m, -500.0, 9000.0),
    )

    if "target" in top:
        if not isinstance(top["target"], dict):
            c.bad("target", f"must be a mapping, got {top['target']!r}")
        else:
            cfg.target = top["target"]
    if "disturbances" in top:
        if not isinstance(top["disturbances"], list):
            c.bad("disturbances", f"must be a list, got {top['disturbances']!r}")
        else:
            cfg.disturbances = top["disturbances"]
    _check_world_sections(c, cfg)
    if c.problems:
        raise ConfigError(c.problems)
    return cfg


def _mocap_faults(c: _Checker, raw: Any) -> list[MocapFault]:
    """``mocap.faults``: a list of scheduled faults, each checked with the key path named."""
    if not isinstance(raw, list):
        c.bad("mocap.faults", f"must be a list, got {raw!r}")
        return []
    out = []
    for j, f in enumerate(raw):
        fp = f"mocap.faults[{j}]"
        fd = c.mapping(f, fp, {"kind", "at_s", "duration_s", "body", "offset_m", "latency_s", "fraction"})
        if not isinstance(f, dict):
            continue
        missing = [k for k in ("kind", "at_s") if k not in fd]
        if missing:
            c.bad(fp, f"needs {' and '.join(missing)}")
            continue
        n_bad = len(c.problems)
        kind = c.choice(fd, "kind", f"{fp}.kind", "", MOCAP_FAULT_KINDS)
        dur = math.inf
        if fd.get("duration_s") is not None:
            dur = c.number(fd, "duration_s", f"{fp}.duration_s", math.inf, 0.0, lo_open=True)
        fault = MocapFault(
            kind=kind,
            at_s=c.number(fd, "at_s", f"{fp}.at_s", 0.0, 0.0),
            duration_s=dur,
            body=c.string(fd, "body", f"{fp}.body", None),
            offset_m=c.vector(fd, "offset_m", f"{fp}.offset_m", np.zeros(3)),
            latency_s=c.number(fd, "latency_s", f"{fp}.latency_s", 0.0, 0.0, 5.0),
            fraction=c.number(fd, "fraction", f"{fp}.fraction", 0.0, 0.0, 1.0),
        )
        needs = {"jump": "offset_m", "spike": "offset_m", "latency": "latency_s", "drop": "fraction"}
        if kind in needs and needs[kind] not in fd:
            c.bad(f"{fp}.{needs[kind]}", f"kind {kind} needs {needs[kind]}")
        for k in ("offset_m", "latency_s", "fraction"):
            if k in fd and needs.get(kind) != k:
                c.bad(f"{fp}.{k}", f"not used by kind {kind or '?'}")
        if len(c.problems) == n_bad:
            out.append(fault)
    return out


def _check_world_sections(c: _Checker, cfg: SimConfig) -> None:
    """The target and disturbance modules validate their own sections; report their errors."""
    from sim.target import target_from_config

    try:
        target_from_config(cfg.target)
    except (ValueError, TypeError, KeyError) as e:
        c.bad("target", str(e))
    if cfg.disturbances:
        try:
            from sim.disturbances import disturbances_from_config
        except ImportError:
            c.bad("disturbances", "this build has no disturbance support (sim.disturbances missing)")
            return
        try:
            disturbances_from_config(cfg.disturbances)
        except (ValueError, TypeError, KeyError) as e:
            c.bad("disturbances", str(e))


def load_config(path: str | Path | None) -> SimConfig:
    """Read and check SIM.yaml (``None`` → the defaults: one PX4 vehicle, static target, mocap on)."""
    if path is None:
        return parse_config({}, "<defaults>")
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError([(str(p), "", f"cannot read: {e.strerror or e}")]) from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError([(str(p), "", f"invalid YAML: {e}")]) from None
    return parse_config(raw if raw is not None else {}, str(p))
