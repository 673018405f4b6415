"""How far a vehicle can get when the autopilot link is cut, and whether the autopilot's own
offboard-loss settings keep that within a bound. Pure: no I/O, no clock.

Runs on whichever thread calls it (the daemon: its event loop, once per pre-flight check, see
:mod:`flightd.vehicle.mission_exec`).

When the MAVLink link to the autopilot is cut, the autopilot flies the last attitude + thrust
setpoint that reached it until its own offboard-loss timeout T has passed (PX4
``COM_OF_LOSS_T``, ArduPilot ``GUID_TIMEOUT``), and only then acts. With the setpoint tilted by
θ at a vehicle speed v, the vehicle covers about

    d = ½ · g · tan(θ) · T² + v · T

before the autopilot acts (the horizontal acceleration of a tilted vehicle that holds its
altitude is g · tan θ). :func:`drift_m` evaluates that at the daemon's own bounds
(``safety.max_tilt_deg`` and the speed bound, :func:`speed_bound_m_s`);
:func:`check_offboard_loss` compares it with ``safety.link_loss_drift_max_m`` and checks the
action the autopilot takes after T. The parameter semantics are those of PX4 v1.14 and later
and ArduCopter 4.x (docs/fault-tests.md#checked-before-flight).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from flightd.control.position import STANDARD_GRAVITY_M_S2
from flightd.errors import FlightdError

#: per autopilot flavour, the parameters the check reads: (name, "float" | "int")
PARAMS: dict[str, tuple[tuple[str, str], ...]] = {
    "px4": (("COM_OF_LOSS_T", "float"), ("COM_OBL_RC_ACT", "int")),
    "ardupilot": (("GUID_TIMEOUT", "float"),),
}

#: the timeout parameter of each flavour (s)
TIMEOUT_PARAM = {"px4": "COM_OF_LOSS_T", "ardupilot": "GUID_TIMEOUT"}

#: PX4 ``COM_OBL_RC_ACT`` (v1.14 and later): value -> (name, safe). Safe actions hold, land or
#: return; altitude and stabilized/manual mode leave the horizontal motion to RC sticks nobody
#: moves (the vehicle keeps drifting), terminate and disarm drop it.
PX4_LOSS_ACTIONS: dict[int, tuple[str, bool]] = {
    0: ("position mode (holds position)", True),
    1: ("altitude mode (no position hold)", False),
    2: ("stabilized/manual mode (no position or altitude hold)", False),
    3: ("return mode", True),
    4: ("land mode", True),
    5: ("hold mode", True),
    6: ("terminate (motors off in the air)", False),
    7: ("disarm (motors off in the air)", False),
}

#: what ArduCopter does after GUID_TIMEOUT with attitude targets (fixed, no parameter)
ARDUPILOT_LOSS_ACTION = "level attitude, climb rate 0, stays in GUIDED (does not brake)"


class LinkLossUnsafe(FlightdError, ValueError):
    """The autopilot's offboard-loss settings let the vehicle get too far, or do something unsafe.

    ``param`` and ``value``: the parameter at fault and its value; ``drift_m`` and ``limit_m``:
    the computed worst-case drift and ``safety.link_loss_drift_max_m`` (NaN when the action, not
    the timeout, is at fault). The message says all of it."""

    def __init__(
        self, reason: str, param: str, value: float, drift_m: float = math.nan, limit_m: float = math.nan
    ):
        self.param = param
        self.value = value
        self.drift_m = drift_m
        self.limit_m = limit_m
        super().__init__(reason)


def _finite_nonneg(name: str, v: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
    return float(v)


def drift_m(
    timeout_s: float, tilt_max_deg: float, speed_max_m_s: float, gravity_m_s2: float = STANDARD_GRAVITY_M_S2
) -> float:
    """m, worst-case horizontal distance covered from the cut until the autopilot acts:
    ``½ g tan(θ_max) T² + v_max T`` (T = ``timeout_s``, θ_max = ``tilt_max_deg`` in [0, 90),
    v_max = ``speed_max_m_s``). Raises ValueError naming a bad argument."""
    t = _finite_nonneg("timeout_s", timeout_s)
    tilt = _finite_nonneg("tilt_max_deg", tilt_max_deg)
    v = _finite_nonneg("speed_max_m_s", speed_max_m_s)
    g = _finite_nonneg("gravity_m_s2", gravity_m_s2)
    if not tilt < 90.0:
        raise ValueError(f"tilt_max_deg must be below 90, got {tilt_max_deg!r}")
    return 0.5 * g * math.tan(math.radians(tilt)) * t * t + v * t


def speed_bound_m_s(reference_speed_m_s: float, cruise_speed_m_s: float) -> float:
    """m/s, the speed the daemon's commands keep the vehicle under: the planner's reference
    moves at most ``reference_speed_m_s`` (``planner.max_speed_m_s``) and the position controller
    closes on it at most at its cruise speed ``k_b b_xy / k_a`` (``cruise_speed_m_s``)."""
    return _finite_nonneg("reference_speed_m_s", reference_speed_m_s) + _finite_nonneg(
        "cruise_speed_m_s", cruise_speed_m_s
    )


@dataclass(frozen=True)
class Bounds:
    """What the check compares with: the daemon's tilt bound (deg), its speed bound (m/s) and
    the largest drift allowed (m, ``safety.link_loss_drift_max_m``)."""

    tilt_max_deg: float
    speed_max_m_s: float
    drift_max_m: float


def check_offboard_loss(autopilot: str, values: Mapping[str, float], bounds: Bounds) -> str:
    """Check the offboard-loss settings ``values`` (parameter name -> value, as read from the
    autopilot: :data:`PARAMS` of ``autopilot``) against ``bounds``.

    Returns a one-line summary when they pass (the parameter, its value, the drift and the
    action). Raises :class:`LinkLossUnsafe` when the drift exceeds ``bounds.drift_max_m`` or the
    action is unsafe, and ValueError when a value is missing or not a number."""
    if autopilot not in PARAMS:
        raise ValueError(f"unknown autopilot {autopilot!r} (expected 'px4' or 'ardupilot')")
    for name, _kind in PARAMS[autopilot]:
        if name not in values:
            raise ValueError(f"{name} missing from the values read")
        v = values[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{name} = {v!r} is not a finite number")
    t_name = TIMEOUT_PARAM[autopilot]
    t = float(values[t_name])
    if t < 0:
        raise LinkLossUnsafe(f"offboard-loss check: {t_name} = {t:g} s is negative", t_name, t)
    d = drift_m(t, bounds.tilt_max_deg, bounds.speed_max_m_s)
    if autopilot == "px4":
        code = int(values["COM_OBL_RC_ACT"])
        action, safe = PX4_LOSS_ACTIONS.get(code, (f"unknown action {code}", False))
        if not safe:
            raise LinkLossUnsafe(
                f"offboard-loss check: COM_OBL_RC_ACT = {code} ({action}) is not a safe offboard-loss "
                "action; set 4 (land), 5 (hold), 3 (return) or 0 (position)",
                "COM_OBL_RC_ACT",
                float(code),
            )
    else:
        action = ARDUPILOT_LOSS_ACTION
    if not d <= bounds.drift_max_m:
        # the T that would pass: solve ½ a T² + v T = d_max for T
        a = STANDARD_GRAVITY_M_S2 * math.tan(math.radians(bounds.tilt_max_deg))
        v = bounds.speed_max_m_s
        t_ok = (
            (-v + math.sqrt(v * v + 2.0 * a * bounds.drift_max_m)) / a
            if a > 0
            else bounds.drift_max_m / max(v, 1e-9)
        )
        t_max = math.floor(t_ok * 100) / 100
        raise LinkLossUnsafe(
            f"offboard-loss check: {t_name} = {t:g} s lets the vehicle drift up to {d:.1f} m before the "
            f"autopilot acts (tilt {bounds.tilt_max_deg:g} deg, speed {v:g} m/s), more than "
            f"safety.link_loss_drift_max_m = {bounds.drift_max_m:g} m; set {t_name} <= {t_max:g} s",
            t_name,
            t,
            d,
            bounds.drift_max_m,
        )
    return f"{t_name} = {t:g} s: drift up to {d:.1f} m <= {bounds.drift_max_m:g} m, then {action}"


__all__ = [
    "ARDUPILOT_LOSS_ACTION",
    "PARAMS",
    "PX4_LOSS_ACTIONS",
    "STANDARD_GRAVITY_M_S2",
    "TIMEOUT_PARAM",
    "Bounds",
    "LinkLossUnsafe",
    "check_offboard_loss",
    "drift_m",
    "speed_bound_m_s",
]
