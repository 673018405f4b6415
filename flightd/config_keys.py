"""Every vehicle-config key, declared once; the typed config classes are built from the list.

Pure declarations, no I/O: imported by whichever thread loads a config (at start-up, or by
``flightd check``). :data:`KEYS` holds one :class:`Key` per leaf of the YAML file, in file
order, stating its kind, default, unit, allowed range and meaning, and where its value lands in
the typed config. From it come

- the validation in :mod:`flightd.config` (types, ranges, choices, required and unknown keys),
- the frozen dataclasses of the typed config (the section classes below and
  :class:`flightd.config.VehicleConfig`; their field names, types and defaults are read off
  the keys, see :func:`built_from_keys`),
- the key reference ``docs/config-reference.md`` (:func:`reference_markdown`).

Keys that configure the planner or the position controller take their defaults from the pure
core's own parameter records (:class:`flightd.planning.surround.PlannerParams`,
:class:`flightd.control.position.PositionGains`), so no default exists twice; ``core`` names the
field a key sets. Units are in the key names (``_m``, ``_s``, ``_ms``, ``_hz``, ``_deg``,
``_rad_s``, ``_m_s``, ``_kg``, ``_n``, ``_norm``) and stated again in ``unit``. World frame ENU.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightd.control.position import PositionGains
from flightd.planning.surround import PlannerParams

#: default of a key that must be given
REQUIRED: Any = type("Required", (), {"__repr__": lambda self: "REQUIRED"})()

#: the value kinds a key can have, and the Python type of the built attribute
KINDS: dict[str, Any] = {
    "int": int,
    "float": float,
    "bool": bool,
    "str": str,
    "str_or_null": str | None,  # a string, or YAML null
    "list_str": tuple[str, ...],  # a YAML list of strings, a tuple in the config
    "list_int": tuple[int, ...],  # a YAML list of integers, a tuple in the config
    "vec3": np.ndarray,  # [x, y, z], an array of shape (3,) in the config
    "float_or_vec3": np.ndarray,  # a number (all three axes) or [x, y, z]
}


@dataclass(frozen=True)
class Key:
    """One leaf of the vehicle file.

    ``path``: dotted YAML path (``control.rate_hz``). ``kind``: one of :data:`KINDS`.
    ``default``: the value when absent (:data:`REQUIRED`: must be given). ``unit``: physical
    unit, ``""`` for a pure number or a name. ``lo``/``hi``: numeric bounds, inclusive unless
    ``lo_open``/``hi_open``. ``choices``: the allowed strings. ``rule``: a further condition
    checked together with other keys, in words (for the reference). ``doc``: meaning.
    ``attr``: where the value lands, ``"section.name"`` in a section dataclass or ``"name"`` on
    ``VehicleConfig`` itself; ``""`` means the same as ``path``, ``None`` that the loader
    folds it into something else (``control.k_t`` into :class:`PositionGains`). ``divisor``:
    the attribute is ``value / divisor`` (``_ms`` keys land in seconds). ``core``: the
    ``PlannerParams`` / ``PositionGains`` field this key sets unchanged.
    """

    path: str
    kind: str
    default: Any = REQUIRED
    unit: str = ""
    doc: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None
    rule: str = ""
    attr: str | None = ""
    divisor: float = 1.0
    core: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"{self.path}: unknown kind {self.kind!r}")
        if self.attr == "":
            object.__setattr__(self, "attr", self.path)

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    @property
    def has_range(self) -> bool:
        return self.lo is not None or self.hi is not None

    def to_attr(self, value: Any) -> Any:
        """The attribute value of a validated YAML value (a new object each call)."""
        k = self.kind
        if k in ("list_str", "list_int"):
            return tuple(value)
        if k in ("vec3", "float_or_vec3"):
            return np.array(value, dtype=float)
        if self.divisor != 1.0:
            return value / self.divisor
        return value


def _core_default(record: Any, name: str) -> Any:
    """A field default of a pure-core parameter record, as its YAML value."""
    val = getattr(record, name)
    return val.tolist() if isinstance(val, np.ndarray) else val


_PLAN = PlannerParams()
_GAINS = PositionGains()


def _plan(name: str, **kw) -> Key:
    """A ``planner`` or ``formation`` key that sets ``PlannerParams.<name>`` (and takes its default)."""
    section = kw.pop("section", "planner")
    return Key(f"{section}.{name}", default=_core_default(_PLAN, name), core=f"PlannerParams.{name}", **kw)


def _gain(name: str, **kw) -> Key:
    """A ``control`` key that sets ``PositionGains.<name>`` (and takes its default)."""
    return Key(
        f"control.{name}", default=_core_default(_GAINS, name), core=f"PositionGains.{name}", attr=None, **kw
    )


_POS = {"lo": 0.0, "lo_open": True}  # a positive number

KEYS: tuple[Key, ...] = (
    Key(
        "include",
        "str_or_null",
        None,
        doc="fleet file with shared defaults (relative to this file)",
        attr=None,
    ),
    # -- vehicle ------------------------------------------------------------------------------
    Key(
        "vehicle.id",
        "int",
        REQUIRED,
        doc="MAVLink system id; body name `uav<id>`",
        lo=1,
        hi=254,
        attr="vehicle_id",
    ),
    Key(
        "vehicle.autopilot",
        "str",
        "px4",
        doc="autopilot flavour (mode numbers, thrust semantics)",
        choices=("px4", "ardupilot"),
        attr="autopilot",
    ),
    Key(
        "vehicle.mavlink_url",
        "str",
        REQUIRED,
        doc="MAVSDK connection URL, e.g. udpin://127.0.0.1:14541",
        rule="udpin://, udpout://, tcpin://, tcpout://HOST:PORT or serial://DEVICE; no localhost",
        attr="mavlink_url",
    ),
    Key(
        "vehicle.connect_timeout_s",
        "float",
        60.0,
        "s",
        "wait for the autopilot per attempt, then retry",
        **_POS,
        attr="connect_timeout_s",
    ),
    Key("vehicle.mass_kg", "float", 1.0, "kg", "vehicle mass for eq. (5)", **_POS, attr="mass_kg"),
    Key(
        "vehicle.max_thrust_n",
        "float",
        20.0,
        "N",
        "collective thrust at thrust 1.0 (worst-case thrust check)",
        **_POS,
        rule="lifts vehicle.mass_kg",
        attr="max_thrust_n",
    ),
    Key(
        "vehicle.hover_thrust_norm",
        "float",
        0.5,
        "0..1",
        "thrust that holds hover (PX4 MPC_THR_HOVER); simulator: 0.49",
        lo=0.05,
        hi=0.95,
        attr="hover_thrust_norm",
    ),
    Key(
        "vehicle.ardupilot.guided_mode",
        "str",
        "guided",
        doc="GUIDED or GUIDED_NOGPS (set after MAVSDK's offboard start)",
        choices=("guided", "guided_nogps"),
        attr="ardupilot.guided_mode",
    ),
    Key(
        "vehicle.ardupilot.guid_options_thrust",
        "bool",
        False,
        doc="GUID_OPTIONS bit 3 set: thrust is thrust, else a climb rate",
        attr="ardupilot.guid_options_thrust",
    ),
    Key(
        "vehicle.ardupilot.climb_rate_max_m_s",
        "float",
        2.5,
        "m/s",
        "PILOT_SPEED_UP/DN: climb rate at thrust 1 / 0",
        **_POS,
        attr="ardupilot.climb_rate_max_m_s",
    ),
    # -- zenoh --------------------------------------------------------------------------------
    Key("zenoh.mode", "str", "peer", doc="Zenoh session mode", choices=("peer", "client", "router")),
    Key(
        "zenoh.listen",
        "list_str",
        [],
        doc="own endpoints, e.g. tcp/127.0.0.1:7451 (always explicit)",
        rule="Zenoh endpoints PROTO/HOST:PORT",
    ),
    Key(
        "zenoh.connect",
        "list_str",
        [],
        doc="endpoints to connect to (mocap bridge, peers, ground station)",
        rule="Zenoh endpoints PROTO/HOST:PORT",
    ),
    Key("zenoh.multicast", "bool", False, doc="multicast scouting (off: it would scout every interface)"),
    Key(
        "zenoh.config_file",
        "str_or_null",
        None,
        doc=(
            "Zenoh JSON5 file (relative to the vehicle file); non-empty listen/connect replace "
            "its endpoints, empty ones keep them (security.md)"
        ),
        rule="the file exists",
    ),
    # -- mocap --------------------------------------------------------------------------------
    Key("mocap.self_key", "str", "", doc="own pose key; empty: `mocap/uav<id>/pose`", attr="mocap_self_key"),
    Key(
        "mocap.target_key",
        "str",
        "mocap/target/pose",
        doc="key of the target's CDR PoseStamped",
        attr="mocap_target_key",
    ),
    Key(
        "mocap.forward",
        "bool",
        True,
        doc="forward the own pose to the autopilot (MAVSDK mocap plugin)",
        attr="mocap_forward",
    ),
    Key(
        "mocap.forward_rate_hz",
        "float",
        40.0,
        "Hz",
        "rate of VISION_POSITION_ESTIMATE to the autopilot",
        lo=30.0,
        hi=50.0,
        attr="mocap_forward_rate_hz",
    ),
    Key(
        "mocap.max_speed_m_s",
        "float",
        10.0,
        "m/s",
        "own body: a pose further from the last one than this speed allows is refused (too_fast)",
        **_POS,
        hi=100.0,
    ),
    Key(
        "mocap.target_max_speed_m_s",
        "float",
        5.0,
        "m/s",
        "the target: as `mocap.max_speed_m_s`",
        **_POS,
        hi=100.0,
    ),
    Key(
        "mocap.arena_min_m",
        "vec3",
        [-20.0, -20.0, -1.0],
        "m",
        "corner of the volume the mocap system sees (ENU); a pose outside it is refused",
    ),
    Key(
        "mocap.arena_max_m",
        "vec3",
        [20.0, 20.0, 10.0],
        "m",
        "corner of the mocap volume (ENU)",
        rule="above arena_min_m on every axis; the arena contains the geofence",
    ),
    Key(
        "mocap.position_noise_m",
        "float",
        0.01,
        "m",
        "position noise allowed on top of the speed limit between two samples",
        lo=0.0,
        hi=0.5,
    ),
    Key(
        "mocap.max_stamp_lead_s",
        "float",
        0.5,
        "s",
        "how far stamps may advance beyond the time passed on our clock (stamp_ahead)",
        **_POS,
        hi=10.0,
    ),
    Key(
        "mocap.jump_bridge_s",
        "float",
        0.1,
        "s",
        "a too-fast sample followed by a plausible one within this is a spike (dropped); "
        "longer is a jump (a fault)",
        **_POS,
        hi=1.0,
    ),
    Key(
        "mocap.replay_window",
        "int",
        256,
        doc="accepted samples remembered per body to recognise a replay",
        lo=1,
        hi=100000,
    ),
    Key(
        "peers",
        "list_int",
        [],
        doc="vehicle ids of the other vehicles of the fleet",
        rule="ids 1..254, not the own id, no duplicates",
    ),
    # -- formation ----------------------------------------------------------------------------
    Key(
        "formation.slots",
        "int",
        1,
        doc="vehicles in the formation",
        lo=1,
        hi=32,
        rule="= 1 + number of peers; ring spacing above the collision hinge",
    ),
    Key(
        "formation.slot",
        "int",
        0,
        doc="own slot (unique in the fleet)",
        lo=0,
        hi=31,
        rule="< formation.slots",
    ),
    _plan(
        "target_distance_m",
        section="formation",
        kind="float",
        unit="m",
        doc="d_iT: circle radius around the target",
        **_POS,
        hi=50.0,
    ),
    Key(
        "formation.circling_rate_rad_s",
        "float",
        abs(_PLAN.circling_rate_rad_s),
        "rad/s",
        "angular speed around the target (signed by direction: PlannerParams.circling_rate_rad_s)",
        lo=0.0,
        hi=2.0,
    ),
    Key(
        "formation.direction",
        "str",
        "ccw" if _PLAN.circling_rate_rad_s >= 0 else "cw",
        doc="ccw (seen from above, ENU) or cw",
        choices=("ccw", "cw"),
    ),
    _plan(
        "altitude_m",
        section="formation",
        kind="float",
        unit="m",
        doc="z_d: ENU altitude of the formation",
        **_POS,
        hi=50.0,
        rule="inside the geofence's z range",
    ),
    # -- planner ------------------------------------------------------------------------------
    Key(
        "planner.rate_hz",
        "float",
        1.0 / _PLAN.period_s,
        "Hz",
        "PSO planning rate (PlannerParams.period_s = 1 / rate_hz)",
        lo=1.0,
        hi=100.0,
        rule="<= control.rate_hz",
    ),
    _plan(
        "safety_distance_m", kind="float", unit="m", doc="c: minimum distance to any other vehicle", **_POS
    ),
    _plan("rho", kind="float", doc="weight of the target-distance term", **_POS),
    _plan("gamma", kind="float", unit="m", doc="gamma of a_ij = 1 + exp((c - d)/gamma)", **_POS),
    _plan("tie_break", kind="float", doc="lambda of lambda |h - eta| (not in the paper)", lo=0.0, hi=10.0),
    _plan(
        "max_speed_m_s",
        kind="float",
        unit="m/s",
        doc="reference speed bound: |h| <= max_speed_m_s / rate_hz",
        **_POS,
        hi=10.0,
        rule="below the controller's cruise speed k_b b_xy / k_a",
    ),
    _plan("particles", kind="int", doc="PSO particles", lo=2, hi=1000),
    _plan("iterations", kind="int", doc="PSO iterations per step (bounded time)", lo=1, hi=1000),
    _plan("inertia", kind="float", doc="PSO inertia weight", lo=0.0, hi=1.0, hi_open=True),
    _plan("cognitive", kind="float", doc="PSO cognitive weight", lo=0.0, hi=5.0),
    _plan("social", kind="float", doc="PSO social weight", lo=0.0, hi=5.0),
    _plan("seed", kind="int", doc="PSO random seed (reproducible runs)", lo=0, hi=2**31 - 1),
    _plan(
        "collision_margin_m",
        kind="float",
        unit="m",
        doc="the collision hinge starts at c + margin (plus the lookahead while closing in)",
        lo=0.0,
        hi=5.0,
    ),
    _plan("collision_weight", kind="float", doc="kappa: slope of the collision hinge", **_POS),
    _plan("target_feedforward", kind="bool", doc="use the target's velocity to predict the next step"),
    Key(
        "planner.own_position",
        "str",
        "reference",
        doc="p_i given to the planner: the last reference (smooth) or the mocap",
        choices=("reference", "measured"),
    ),
    Key(
        "planner.reanchor_distance_m",
        "float",
        _PLAN.reference_leash_m,
        "m",
        "reference mode: re-anchor on the mocap beyond this (PlannerParams.reference_leash_m)",
        **_POS,
        hi=10.0,
    ),
    # -- control ------------------------------------------------------------------------------
    Key("control.rate_hz", "float", 100.0, "Hz", "attitude + thrust setpoints per second", lo=20.0, hi=500.0),
    _gain(
        "k_t",
        kind="float_or_vec3",
        unit="1/s",
        doc="K_t diagonal (a number or [x, y, z]), eq. (5)",
        rule="eq. (5) gain conditions",
    ),
    _gain(
        "k_a", kind="float_or_vec3", unit="1/s", doc="K_a diagonal, eq. (5)", rule="eq. (5) gain conditions"
    ),
    _gain(
        "k_b", kind="float_or_vec3", unit="1/s", doc="K_b diagonal, eq. (5)", rule="eq. (5) gain conditions"
    ),
    _gain(
        "a_xy",
        kind="float",
        unit="m/s² ÷ k_t",
        doc="sigma_a horizontal bound: horizontal acceleration at most k_t a_xy",
        **_POS,
        rule="a_xy > 2 k_b b_xy; worst-case tilt and thrust",
    ),
    _gain(
        "a_z",
        kind="float",
        unit="m/s² ÷ k_t",
        doc="sigma_a vertical bound",
        **_POS,
        rule="a_z > 2 k_bz b_z; k_tz a_z < g",
    ),
    _gain("b_xy", kind="float", unit="m/s", doc="sigma_b horizontal bound", **_POS),
    _gain("b_z", kind="float", unit="m/s", doc="sigma_b vertical bound", **_POS),
    Key(
        "control.velocity_filter_tau_s",
        "float",
        0.04,
        "s",
        "low-pass time constant of the mocap velocity estimate",
        lo=0.0,
        hi=1.0,
    ),
    Key(
        "control.takeoff_rate_m_s", "float", 0.5, "m/s", "rate of the take-off reference ramp", **_POS, hi=5.0
    ),
    Key(
        "control.landing_rate_m_s", "float", 0.4, "m/s", "rate of the landing reference ramp", **_POS, hi=5.0
    ),
    Key(
        "control.idle_thrust_norm",
        "float",
        0.05,
        "0..1",
        "thrust on the ground (warm-up, touchdown)",
        lo=0.0,
        hi=0.3,
    ),
    Key(
        "control.realtime_priority",
        "int",
        0,
        doc="SCHED_FIFO priority P: control thread P, Zenoh P+1, the rest P-10 (0: off)",
        lo=0,
        hi=99,
    ),
    Key(
        "control.slice_us",
        "int",
        0,
        "us",
        "at normal priority (realtime_priority 0 or refused): EEVDF time slice of every thread "
        "of the daemon, Linux >= 6.12 (0: the kernel's default)",
        lo=0,
        hi=100000,
        rule="0 or 100..100000",
    ),
    Key(
        "control.trigger",
        "str",
        "timer",
        doc="tick on a free timer, or phase-locked to own mocap",
        choices=("timer", "mocap"),
    ),
    Key(
        "control.mocap_window_ms",
        "float",
        1.5,
        "ms",
        "trigger mocap: how long a tick waits past a sample's expected arrival",
        lo=0.2,
        hi=5.0,
        rule="<= a quarter of the control period",
        attr="control.mocap_window_s",
        divisor=1000.0,
    ),
    Key(
        "control.mocap_hold_ms",
        "float",
        1.0,
        "ms",
        "trigger mocap: a tick never fires before this long past the expected arrival",
        lo=-5.0,
        hi=5.0,
        rule="-mocap_window_ms .. mocap_window_ms",
        attr="control.mocap_hold_s",
        divisor=1000.0,
    ),
    Key(
        "control.mocap_jitter_budget_ms",
        "float",
        0.3,
        "ms",
        "trigger mocap: the period deviation the arrivals may add; above 0 the hold follows them, "
        "set to the 99.5 % quantile of the last 1000 ticks' phase errors (a tick without its "
        "sample counting at the window's close) less this, never above mocap_hold_ms "
        "(0: the fixed mocap_hold_ms). The default leaves most of a 1 ms jitter p99 to the "
        "wake-ups and the phase corrections, which add theirs at any hold",
        lo=0.0,
        hi=5.0,
        rule="<= mocap_window_ms",
        attr="control.mocap_jitter_budget_s",
        divisor=1000.0,
    ),
    Key(
        "control.hover_thrust_estimator.enabled",
        "bool",
        True,
        doc="map thrust with an online hover-thrust estimate instead of vehicle.hover_thrust_norm "
        "(not in ArduPilot climb-rate mode)",
        attr="hover_thrust_estimator.enabled",
    ),
    Key(
        "control.hover_thrust_estimator.initial_std_norm",
        "float",
        0.1,
        "0..1",
        "1 sigma of vehicle.hover_thrust_norm at each take-off",
        **_POS,
        hi=0.5,
        attr="hover_thrust_estimator.initial_std_norm",
    ),
    Key(
        "control.hover_thrust_estimator.process_noise_std",
        "float",
        0.0036,
        "1/√s (of 0..1)",
        "how fast the true hover thrust may drift (1 sigma per √s; battery sag)",
        lo=0.0,
        hi=0.1,
        attr="hover_thrust_estimator.process_noise_std",
    ),
    Key(
        "control.hover_thrust_estimator.accel_noise_std_m_s2",
        "float",
        0.5,
        "m/s²",
        "initial 1 sigma of the vertical acceleration from differenced mocap (adapted in flight)",
        **_POS,
        hi=20.0,
        attr="hover_thrust_estimator.accel_noise_std_m_s2",
    ),
    Key(
        "control.hover_thrust_estimator.gate_sigma",
        "float",
        3.0,
        "sigma",
        "innovation gate: a measurement further off is rejected",
        lo=1.0,
        hi=10.0,
        attr="hover_thrust_estimator.gate_sigma",
    ),
    Key(
        "control.hover_thrust_estimator.min_norm",
        "float",
        0.1,
        "0..1",
        "lower bound of the estimate",
        **_POS,
        hi=1.0,
        hi_open=True,
        rule="< vehicle.hover_thrust_norm",
        attr="hover_thrust_estimator.min_norm",
    ),
    Key(
        "control.hover_thrust_estimator.max_norm",
        "float",
        0.9,
        "0..1",
        "upper bound of the estimate",
        **_POS,
        hi=1.0,
        rule="> vehicle.hover_thrust_norm",
        attr="hover_thrust_estimator.max_norm",
    ),
    Key(
        "control.hover_thrust_estimator.liftoff_ramp_rate",
        "float",
        0.1,
        "1/s",
        "take-off, still on the ground with the reference above it: the estimate rises this fast (0: off)",
        lo=0.0,
        hi=1.0,
        attr="hover_thrust_estimator.liftoff_ramp_rate",
    ),
    # -- mission ------------------------------------------------------------------------------
    Key("mission.autostart", "bool", False, doc="start by itself once ready (never after coming up passive)"),
    Key(
        "mission.setpoint_warmup_s",
        "float",
        1.2,
        "s",
        "setpoints streamed before switching to offboard",
        lo=1.0,
        hi=10.0,
    ),
    Key("mission.takeoff_tolerance_m", "float", 0.1, "m", "|z - z_d| that ends the take-off", **_POS, hi=1.0),
    Key(
        "mission.ground_altitude_m",
        "float",
        0.15,
        "m",
        "height above the take-off ground that counts as touchdown",
        **_POS,
        hi=2.0,
    ),
    Key("mission.land_timeout_s", "float", 30.0, "s", "landing longer than this: failsafe land", **_POS),
    Key(
        "mission.disarm_timeout_s",
        "float",
        10.0,
        "s",
        "disarm not confirmed after this: logged, retried",
        **_POS,
    ),
    Key(
        "mission.shutdown_timeout_s",
        "float",
        40.0,
        "s",
        "SIGTERM in flight: land within this, else failsafe and exit",
        **_POS,
    ),
    Key("mission.arm_retries", "int", 3, doc="arming attempts", lo=1, hi=20),
    # -- safety -------------------------------------------------------------------------------
    Key("safety.geofence_min_m", "vec3", [-10.0, -10.0, -0.5], "m", "geofence box corner (ENU)"),
    Key(
        "safety.geofence_max_m",
        "vec3",
        [10.0, 10.0, 5.0],
        "m",
        "geofence box corner (ENU)",
        rule="above geofence_min_m on every axis",
    ),
    Key(
        "safety.mocap_timeout_s",
        "float",
        0.3,
        "s",
        "own mocap older than this: failsafe",
        **_POS,
        hi=5.0,
        rule=">= two control periods",
    ),
    Key(
        "safety.target_timeout_s",
        "float",
        0.5,
        "s",
        "target older than this: hold, face its last position",
        **_POS,
        hi=10.0,
    ),
    Key(
        "safety.peer_timeout_s",
        "float",
        1.0,
        "s",
        "peer state older than this: dropped from the planner",
        **_POS,
        hi=30.0,
    ),
    Key(
        "safety.peer_forget_s",
        "float",
        10.0,
        "s",
        "how long a lost peer's last position stays an obstacle",
        **_POS,
        hi=600.0,
    ),
    Key(
        "safety.max_tilt_deg",
        "float",
        35.0,
        "deg",
        "tilt bound (gain check, and the last gate before sending)",
        lo=1.0,
        hi=80.0,
    ),
    Key(
        "safety.link_loss_drift_max_m",
        "float",
        5.0,
        "m",
        "worst-case drift allowed while the autopilot still flies the last setpoint after the link is "
        "cut: 1/2 g tan(max_tilt_deg) T^2 + v_max T with T its offboard-loss timeout (COM_OF_LOSS_T / "
        "GUID_TIMEOUT); more, or an unsafe loss action, refuses arming (pre-flight check)",
        **_POS,
        hi=100.0,
    ),
    Key(
        "safety.failsafe",
        "str",
        "land",
        doc="what the autopilot is told after offboard is stopped",
        choices=("land", "hold"),
    ),
    Key(
        "safety.mocap_frozen_s",
        "float",
        0.3,
        "s",
        "own pose bit-identical this long while in the air (fresh stamps or not): frozen, a fault",
        **_POS,
        hi=5.0,
    ),
    Key(
        "safety.mocap_latency_warn_s",
        "float",
        0.05,
        "s",
        "own or target mocap later than its best recent arrival by this: reported",
        **_POS,
        hi=5.0,
    ),
    Key(
        "safety.mocap_latency_max_s",
        "float",
        0.25,
        "s",
        "own mocap later than its best recent arrival by this: failsafe (pre-flight check fails)",
        **_POS,
        hi=5.0,
        rule="above mocap_latency_warn_s",
    ),
    Key(
        "safety.crosscheck_tilt_deg",
        "float",
        20.0,
        "deg",
        "mocap tilt and the autopilot's (IMU) tilt further apart than this: disagreement",
        **_POS,
        hi=90.0,
    ),
    Key(
        "safety.crosscheck_velocity_m_s",
        "float",
        1.5,
        "m/s",
        "mocap velocity and the autopilot's estimate further apart than this: disagreement",
        **_POS,
        hi=20.0,
    ),
    Key(
        "safety.crosscheck_s",
        "float",
        0.5,
        "s",
        "a disagreement with the autopilot sustained this long is a mocap fault",
        **_POS,
        hi=10.0,
    ),
    Key(
        "safety.mocap_reset_stable_s",
        "float",
        2.0,
        "s",
        "on the ground, a new track after a jump must be consistent this long before "
        "`start` can accept it (the target's is taken then)",
        **_POS,
        hi=60.0,
    ),
    Key(
        "safety.loop_budget_s",
        "float",
        0.1,
        "s",
        "largest control-loop gap before the failsafe",
        **_POS,
        hi=5.0,
        rule=">= two control periods",
    ),
    # -- state, log, debug --------------------------------------------------------------------
    Key(
        "state.publish_rate_hz",
        "float",
        25.0,
        "Hz",
        "VehicleState rate on `flightd/<id>/state`",
        lo=20.0,
        hi=200.0,
        attr="state_publish_rate_hz",
    ),
    Key("log.dir", "str", "runs/flightd", doc="directory of the MCAP flight logs", attr="log_dir"),
    Key(
        "log.level",
        "str",
        "INFO",
        doc="logging level",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        attr="log_level",
    ),
    Key("log.flight_log", "bool", True, doc="write an MCAP flight log per run", attr="flight_log"),
    Key(
        "debug.allow_stall",
        "bool",
        False,
        doc="test hook: accept the debug_stall command",
        attr="allow_stall",
    ),
)

KEY_BY_PATH: dict[str, Key] = {k.path: k for k in KEYS}
#: the ``control`` keys folded into :class:`PositionGains` (``ControlConfig.gains``)
GAIN_KEYS: tuple[str, ...] = tuple(
    k.path.split(".", 1)[1] for k in KEYS if k.core.startswith("PositionGains.")
)


# ---------------------------------------------------------------------------------------------
# The typed config, built from KEYS
# ---------------------------------------------------------------------------------------------

_SECTION_CLASSES: dict[str, type] = {}


def _attr_field(key: Key, with_default: bool):
    if not with_default or key.required:
        return field()
    value = key.to_attr(key.default)
    if isinstance(value, np.ndarray | list | dict):
        return field(default_factory=lambda: key.to_attr(key.default))
    return field(default=value)


def built_from_keys(section: str, *, defaults: bool = True):
    """Class decorator: a frozen dataclass whose fields are the keys whose ``attr`` lies in
    ``section`` ("" for ``flightd.config.VehicleConfig`` itself, which also gets one field per
    section class). Fields written in the class body stay: those without a default go first, those
    with one last. Properties and methods of the body are kept."""

    def deco(cls):
        body = dict(inspect.get_annotations(cls))
        head = {n: t for n, t in body.items() if n not in cls.__dict__}
        tail = {n: t for n, t in body.items() if n in cls.__dict__}
        ann: dict[str, Any] = dict(head)
        seen_sections: set[str] = set()
        for key in KEYS:
            if key.attr is None:
                continue
            owner, _, name = key.attr.rpartition(".")
            if owner == section:
                ann[name] = KINDS[key.kind]
                setattr(cls, name, _attr_field(key, defaults))
            elif section == "" and owner not in seen_sections:
                seen_sections.add(owner)
                ann[owner] = _SECTION_CLASSES[owner]
        ann.update(tail)
        cls.__annotations__ = ann
        built = dataclass(frozen=True)(cls)
        if section:
            _SECTION_CLASSES[section] = built
        return built

    return deco


@built_from_keys("ardupilot")
class ArduPilotConfig:
    """ArduPilot specifics (``vehicle.ardupilot``). ``guid_options_thrust``: GUID_OPTIONS bit 3."""


@built_from_keys("zenoh")
class ZenohSettings:
    """Session settings (``zenoh``) handed to :func:`flightd.io.bus.zenoh_config`."""


@built_from_keys("formation")
class FormationConfig:
    """Formation: ``slots`` vehicles on a circle of ``target_distance_m``; own ``slot``."""

    @property
    def signed_circling_rate_rad_s(self) -> float:
        """Counter-clockwise (seen from above, ENU) is positive."""
        return self.circling_rate_rad_s if self.direction == "ccw" else -self.circling_rate_rad_s


@built_from_keys("planner")
class PlannerConfig:
    """The ``planner`` section (see :func:`flightd.config.make_planner_params`)."""


@built_from_keys("control")
class ControlConfig:
    """The ``control`` section. ``gains`` holds ``k_t`` .. ``b_z`` (eq. 5); the ``_ms`` keys
    land in seconds (``mocap_window_s``, ``mocap_hold_s``, ``mocap_jitter_budget_s``)."""

    gains: PositionGains = field(default_factory=PositionGains)


@built_from_keys("hover_thrust_estimator")
class HoverThrustEstimatorConfig:
    """``control.hover_thrust_estimator``: the online hover-thrust estimate
    (:class:`flightd.control.hover_thrust.HoverThrustEstimator`, fed by
    :class:`flightd.vehicle.control_step.ControlStep`)."""


@built_from_keys("mission")
class MissionConfig:
    """The ``mission`` section: start, warm-up, take-off, landing and shutdown."""


@built_from_keys("mocap")
class MocapGateConfig:
    """The plausibility limits of the ``mocap`` section (:class:`flightd.io.plausibility.PoseGate`);
    the keys and forwarding settings land on :class:`flightd.config.VehicleConfig` itself."""


@built_from_keys("safety")
class SafetyConfig:
    """The ``safety`` section: geofence (ENU arrays, shape (3,)), timeouts, tilt, failsafe."""


# ---------------------------------------------------------------------------------------------
# The key reference
# ---------------------------------------------------------------------------------------------


def _num(v: float, kind: str) -> str:
    return str(int(v)) if kind == "int" else f"{v:g}"


def range_text(key: Key) -> str:
    """The allowed values of ``key`` in words: bounds, choices and the cross-key rule."""
    parts = []
    if key.choices:
        parts.append(" / ".join(key.choices))
    if key.lo is not None:
        parts.append(f"{'>' if key.lo_open else '>='} {_num(key.lo, key.kind)}")
    if key.hi is not None:
        parts.append(f"{'<' if key.hi_open else '<='} {_num(key.hi, key.kind)}")
    if key.rule:
        parts.append(key.rule)
    return ", ".join(parts)


def default_text(key: Key) -> str:
    """The default as it would be written in YAML."""
    if key.required:
        return "**required**"
    v = key.default
    if v is None:
        return "`null`"
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, str):
        return f"`{v}`" if v else '`""`'
    if isinstance(v, list):
        return "`[" + ", ".join(repr(x) for x in v) + "]`"
    if isinstance(v, float):
        return f"`{v!r}`"
    return f"`{v}`"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def reference_markdown() -> str:
    """The key reference (``docs/config-reference.md``), generated from :data:`KEYS`."""
    lines = [
        "# Vehicle config: every key",
        "",
        "<!-- Generated from flightd/config_keys.py by `python -m flightd.config --markdown`;",
        "     edit the declarations there, not this file (a test compares the two). -->",
        "",
        "Each key of a vehicle file (`flightd run --config`, `flightd check`), with its type,",
        "default, unit and allowed values. Types: `int`, `float` (an integer is accepted),",
        "`bool` (`true` / `false`), `str`, `str_or_null` (a string or `null`), `list_str` and",
        "`list_int` (YAML lists), `vec3` (`[x, y, z]`), `float_or_vec3` (one number for all",
        "three axes, or `[x, y, z]`). Numbers must be finite. Allowed values after the bounds",
        "name the conditions `flightd check` tests together with other keys. Planner and",
        "controller defaults are those of the pure core (`PlannerParams`, `PositionGains`).",
        "",
        "| key | type | default | unit | allowed | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for k in KEYS:
        row = [f"`{k.path}`", k.kind, default_text(k), k.unit, range_text(k), k.doc]
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return "\n".join(lines) + "\n"


def check_declarations() -> list[str]:
    """Internal consistency of :data:`KEYS` (every default passes its own bounds, attributes
    are unique, core fields exist); the tests call it."""
    out: list[str] = []
    attrs = [k.attr for k in KEYS if k.attr is not None]
    for a in {a for a in attrs if attrs.count(a) > 1}:
        out.append(f"attribute {a} set by two keys")
    core_fields = {
        "PlannerParams": {f.name for f in dataclasses.fields(PlannerParams)},
        "PositionGains": {f.name for f in dataclasses.fields(PositionGains)},
    }
    for k in KEYS:
        if k.core:
            cls, _, name = k.core.partition(".")
            if name not in core_fields.get(cls, ()):
                out.append(f"{k.path}: no field {k.core}")
        v = k.default
        if k.choices and v not in k.choices:
            out.append(f"{k.path}: default {v!r} not among {k.choices}")
        if isinstance(v, bool) or not isinstance(v, int | float):
            continue
        if not math.isfinite(v):
            out.append(f"{k.path}: default {v} not finite")
        if k.lo is not None and (v <= k.lo if k.lo_open else v < k.lo):
            out.append(f"{k.path}: default {v} below its bound {k.lo}")
        if k.hi is not None and (v >= k.hi if k.hi_open else v > k.hi):
            out.append(f"{k.path}: default {v} above its bound {k.hi}")
    return out
