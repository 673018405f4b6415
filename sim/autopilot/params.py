"""Parameter tables of the simulated autopilots: the parameters the model honours, with units.
Pure data and wire encodings, used from whichever thread builds or runs an autopilot.

Each flavour exposes only parameters it actually uses; PARAM_SET of any other name is refused
(PARAM_VALUE is not echoed, as a real autopilot does for an unknown name). Values are checked
against ``[min, max]`` before they are stored.

On the wire, PX4 packs INT32 parameters *bytewise* into the float field of PARAM_VALUE /
PARAM_SET, ArduPilot casts them (``float(int)``); MAVSDK picks the encoding from the autopilot
type in the heartbeat, so the simulator must do the same.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

# MAV_PARAM_TYPE
PARAM_TYPE_INT8 = 2
PARAM_TYPE_INT16 = 4
PARAM_TYPE_INT32 = 6
PARAM_TYPE_REAL32 = 9

_INT_TYPES = (PARAM_TYPE_INT8, PARAM_TYPE_INT16, PARAM_TYPE_INT32)


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (≤ 16 chars), MAV_PARAM_TYPE, default, inclusive bounds, meaning."""

    name: str
    param_type: int
    default: float
    min_value: float
    max_value: float
    doc: str

    @property
    def is_int(self) -> bool:
        return self.param_type in _INT_TYPES

    def check(self, value) -> float | int:
        """The value as stored (int for integer types); raises ValueError naming the problem."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{self.name}: {value!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{self.name}: {value!r} is not finite")
        if self.is_int:
            if v != int(v):
                raise ValueError(f"{self.name}: {value!r} is not an integer")
            v = int(v)
        if not self.min_value <= v <= self.max_value:
            raise ValueError(f"{self.name}: {value!r} outside [{self.min_value:g}, {self.max_value:g}]")
        return v


def _table(*specs: ParamSpec) -> dict[str, ParamSpec]:
    return {s.name: s for s in specs}


PX4_PARAMS = _table(
    ParamSpec(
        "COM_OF_LOSS_T",
        PARAM_TYPE_REAL32,
        1.0,
        0.0,
        60.0,
        "offboard setpoint loss timeout [s] before COM_OBL_RC_ACT runs",
    ),
    ParamSpec(
        "COM_OBL_RC_ACT",
        PARAM_TYPE_INT32,
        0,
        0,
        7,
        "offboard loss action: 0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold, "
        "6 terminate, 7 disarm",
    ),
    ParamSpec(
        "MPC_THR_HOVER",
        PARAM_TYPE_REAL32,
        0.5,
        0.1,
        0.8,
        "hover thrust [0..1]; reported only: attitude-offboard thrust is not scaled by it",
    ),
    ParamSpec(
        "COM_DISARM_LAND",
        PARAM_TYPE_REAL32,
        2.0,
        -1.0,
        20.0,
        "auto-disarm delay after landing [s] (<= 0 disables)",
    ),
    ParamSpec(
        "COM_DISARM_PRFLT",
        PARAM_TYPE_REAL32,
        10.0,
        -1.0,
        30.0,
        "auto-disarm when armed on the ground without takeoff [s] (<= 0 disables)",
    ),
    ParamSpec("MIS_TAKEOFF_ALT", PARAM_TYPE_REAL32, 2.5, 0.0, 100.0, "takeoff altitude above home [m]"),
    ParamSpec(
        "EKF2_EV_DELAY",
        PARAM_TYPE_REAL32,
        0.0,
        0.0,
        300.0,
        "vision delay [ms]: a vision position is fused at its arrival minus this (estimate: vision)",
    ),
    ParamSpec("MPC_LAND_SPEED", PARAM_TYPE_REAL32, 0.7, 0.1, 3.0, "landing descent speed [m/s]"),
    ParamSpec("MPC_TKO_SPEED", PARAM_TYPE_REAL32, 1.5, 0.3, 5.0, "takeoff climb speed [m/s]"),
    ParamSpec(
        "SIM_CRASH_SPD",
        PARAM_TYPE_REAL32,
        3.0,
        0.5,
        50.0,
        "simulator only: touchdown speed [m/s] above which the vehicle is crashed",
    ),
    ParamSpec(
        "SIM_Z_ACC_I",
        PARAM_TYPE_REAL32,
        2.0,
        0.0,
        10.0,
        "simulator only: vertical acceleration-error integral gain [1/s] of the own position modes",
    ),
)

ARDUPILOT_PARAMS = _table(
    ParamSpec(
        "VISO_DELAY_MS",
        PARAM_TYPE_INT16,
        10,
        0,
        250,
        "vision delay [ms]: a vision position is fused at its arrival minus this (estimate: vision)",
    ),
    ParamSpec(
        "GUID_OPTIONS",
        PARAM_TYPE_INT32,
        0,
        0,
        65535,
        "GUIDED options bitmask; bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not climb rate",
    ),
    ParamSpec(
        "GUID_TIMEOUT",
        PARAM_TYPE_REAL32,
        3.0,
        0.1,
        5.0,
        "GUIDED attitude-target timeout [s]: then level and hold altitude",
    ),
    ParamSpec(
        "PILOT_TKOFF_ALT",
        PARAM_TYPE_REAL32,
        250.0,
        0.0,
        10000.0,
        "takeoff altitude [cm] used when MAV_CMD_NAV_TAKEOFF gives none",
    ),
    ParamSpec(
        "PILOT_SPEED_UP",
        PARAM_TYPE_INT16,
        250,
        10,
        1000,
        "max climb rate [cm/s]: thrust 1.0 in climb-rate mode",
    ),
    ParamSpec(
        "PILOT_SPEED_DN",
        PARAM_TYPE_INT16,
        150,
        10,
        500,
        "max descent rate [cm/s]: thrust 0.0 in climb-rate mode",
    ),
    ParamSpec("LAND_SPEED", PARAM_TYPE_INT16, 50, 30, 200, "LAND final descent speed [cm/s]"),
    ParamSpec(
        "MOT_THST_HOVER", PARAM_TYPE_REAL32, 0.49, 0.125, 0.6875, "hover throttle [0..1]; reported only"
    ),
    ParamSpec("DISARM_DELAY", PARAM_TYPE_INT16, 10, 0, 127, "auto-disarm delay when landed [s] (0 disables)"),
    ParamSpec(
        "SIM_CRASH_SPD",
        PARAM_TYPE_REAL32,
        3.0,
        0.5,
        50.0,
        "simulator only: touchdown speed [m/s] above which the vehicle is crashed",
    ),
    ParamSpec(
        "SIM_Z_ACC_I",
        PARAM_TYPE_REAL32,
        2.0,
        0.0,
        10.0,
        "simulator only: vertical acceleration-error integral gain [1/s] of the own position modes",
    ),
)


def _inner_table(
    defaults: dict[str, float], meta: dict[str, tuple[float, float, str]]
) -> dict[str, ParamSpec]:
    return _table(
        *(ParamSpec(n, PARAM_TYPE_REAL32, defaults[n], meta[n][0], meta[n][1], meta[n][2]) for n in defaults)
    )


def _px4_inner_meta() -> dict[str, tuple[float, float, str]]:
    m: dict[str, tuple[float, float, str]] = {
        "MC_ROLL_P": (0.0, 12.0, "roll angle P gain [1/s]"),
        "MC_PITCH_P": (0.0, 12.0, "pitch angle P gain [1/s]"),
        "MC_YAW_P": (0.0, 5.0, "yaw angle P gain [1/s]"),
        "MC_YAW_WEIGHT": (0.0, 1.0, "yaw weight of the attitude error (tilt first)"),
        "MC_ROLLRATE_MAX": (0.0, 1800.0, "roll rate limit [deg/s]"),
        "MC_PITCHRATE_MAX": (0.0, 1800.0, "pitch rate limit [deg/s]"),
        "MC_YAWRATE_MAX": (0.0, 1800.0, "yaw rate limit [deg/s]"),
        "MC_RR_INT_LIM": (0.0, 1.0, "roll rate integrator limit (normalised torque)"),
        "MC_PR_INT_LIM": (0.0, 1.0, "pitch rate integrator limit (normalised torque)"),
        "MC_YR_INT_LIM": (0.0, 1.0, "yaw rate integrator limit (normalised torque)"),
        "IMU_GYRO_CUTOFF": (0.0, 1000.0, "gyro low-pass cutoff [Hz] (0 = off)"),
        "IMU_DGYRO_CUTOFF": (0.0, 1000.0, "rate-derivative (D term) low-pass cutoff [Hz] (0 = off)"),
    }
    for axis in ("ROLL", "PITCH", "YAW"):
        m[f"MC_{axis}RATE_P"] = (0.0, 0.6, f"{axis.lower()} rate P gain [per rad/s]")
        m[f"MC_{axis}RATE_I"] = (0.0, 1.0, f"{axis.lower()} rate I gain")
        m[f"MC_{axis}RATE_D"] = (0.0, 0.01, f"{axis.lower()} rate D gain")
        m[f"MC_{axis}RATE_FF"] = (0.0, 1.0, f"{axis.lower()} rate feed-forward")
        m[f"MC_{axis}RATE_K"] = (0.01, 5.0, f"{axis.lower()} rate controller gain (scales P, I, D)")
    return m


def _ardupilot_inner_meta() -> dict[str, tuple[float, float, str]]:
    m: dict[str, tuple[float, float, str]] = {
        "ATC_INPUT_TC": (0.0, 1.0, "attitude input time constant [s] (input shaping)"),
        "ATC_RATE_FF_ENAB": (0.0, 1.0, "1: input shaping and rate feed-forward on"),
    }
    for a, name in (("RLL", "roll"), ("PIT", "pitch"), ("YAW", "yaw")):
        m[f"ATC_ANG_{a}_P"] = (0.0, 12.0, f"{name} angle P gain [1/s]")
        m[f"ATC_RAT_{a}_P"] = (0.0, 2.0, f"{name} rate P gain")
        m[f"ATC_RAT_{a}_I"] = (0.0, 2.0, f"{name} rate I gain")
        m[f"ATC_RAT_{a}_D"] = (0.0, 0.05, f"{name} rate D gain")
        m[f"ATC_RAT_{a}_FF"] = (0.0, 0.5, f"{name} rate feed-forward")
        m[f"ATC_RAT_{a}_IMAX"] = (0.0, 1.0, f"{name} rate integrator limit")
        m[f"ATC_RAT_{a}_FLTT"] = (0.0, 100.0, f"{name} rate target filter [Hz] (0 = off)")
        m[f"ATC_RAT_{a}_FLTE"] = (0.0, 100.0, f"{name} rate error filter [Hz] (0 = off)")
        m[f"ATC_RAT_{a}_FLTD"] = (0.0, 100.0, f"{name} rate derivative filter [Hz] (0 = off)")
    for ax, name in (("R", "roll"), ("P", "pitch"), ("Y", "yaw")):
        m[f"ATC_ACCEL_{ax}_MAX"] = (0.0, 180000.0, f"{name} acceleration limit [cdeg/s²] (0 = off)")
        m[f"ATC_RATE_{ax}_MAX"] = (0.0, 1080.0, f"{name} rate limit [deg/s] (0 = off)")
    return m


def px4_inner_params() -> dict[str, ParamSpec]:
    """PX4's inner-loop parameters (``inner_loop: px4``), PX4 defaults, and THR_MDL_FAC."""
    from sim.inner.px4 import PX4_INNER_DEFAULTS

    t = _inner_table(PX4_INNER_DEFAULTS, _px4_inner_meta())
    t["THR_MDL_FAC"] = ParamSpec(
        "THR_MDL_FAC",
        PARAM_TYPE_REAL32,
        0.0,
        0.0,
        1.0,
        "thrust curve used to linearise motor commands (default: the airframe's true curve)",
    )
    return t


def ardupilot_inner_params() -> dict[str, ParamSpec]:
    """ArduCopter's inner-loop parameters (``inner_loop: ardupilot``), Copter defaults, and
    MOT_THST_EXPO."""
    from sim.inner.ardupilot import ARDUPILOT_INNER_DEFAULTS

    t = _inner_table(ARDUPILOT_INNER_DEFAULTS, _ardupilot_inner_meta())
    t["MOT_THST_EXPO"] = ParamSpec(
        "MOT_THST_EXPO",
        PARAM_TYPE_REAL32,
        0.65,
        -1.0,
        1.0,
        "thrust curve used to linearise motor commands (default: the airframe's true curve)",
    )
    return t


#: name of the autopilot parameter that linearises the motors' thrust curve, per inner loop
THRUST_CURVE_PARAM = {"px4": "THR_MDL_FAC", "ardupilot": "MOT_THST_EXPO"}


def params_for(flavour: str, inner_loop: str = "paper") -> dict[str, ParamSpec]:
    """Parameter table of ``flavour`` ('px4' or 'ardupilot'); with the flavour's own inner loop
    (``inner_loop`` equal to the flavour) its gains, limits and thrust curve too."""
    if flavour == "px4":
        base = PX4_PARAMS
        inner = px4_inner_params if inner_loop == "px4" else None
    elif flavour == "ardupilot":
        base = ARDUPILOT_PARAMS
        inner = ardupilot_inner_params if inner_loop == "ardupilot" else None
    else:
        raise ValueError(f"unknown autopilot flavour {flavour!r} (expected 'px4' or 'ardupilot')")
    if inner_loop not in ("paper", flavour):
        raise ValueError(
            f"inner loop {inner_loop!r} does not fit the {flavour} flavour (use paper or {flavour})"
        )
    return base if inner is None else {**base, **inner()}


def encode_wire(spec: ParamSpec, value: float | int, bytewise: bool) -> float:
    """Value → the float field of PARAM_VALUE (PX4: INT32 bits reinterpreted; ArduPilot: cast)."""
    if not spec.is_int:
        return float(value)
    if bytewise:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_wire(param_type: int, wire_value: float, bytewise: bool) -> float:
    """The float field of PARAM_SET → a number, the inverse of :func:`encode_wire`.

    ``param_type`` is the sender's claim; for integer types with PX4 (bytewise) the float's bits
    are reinterpreted as the integer (INT8/INT16 sign-extended from the low bytes).
    """
    if param_type in _INT_TYPES and bytewise:
        raw = struct.unpack("<i", struct.pack("<f", float(wire_value)))[0]
        if param_type == PARAM_TYPE_INT8:
            raw = struct.unpack("<b", struct.pack("<B", raw & 0xFF))[0]
        elif param_type == PARAM_TYPE_INT16:
            raw = struct.unpack("<h", struct.pack("<H", raw & 0xFFFF))[0]
        return float(raw)
    return float(wire_value)
