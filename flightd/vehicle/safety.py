"""Safety rules of the daemon, pure (no I/O, no clocks of their own: times are passed in).

Threads: :func:`evaluate` and :func:`setpoint_problem` run on the control thread, the
:class:`LoopWatchdog` is beaten by it and read by the safety thread (:mod:`flightd.vehicle.gate`),
the :class:`Geofence` is immutable and shared.

- :class:`Geofence`: a box in ENU; references are clipped into it, the vehicle outside it is a
  failsafe.
- :class:`LoopWatchdog`: the control loop's heartbeat; a gap beyond the budget is a stall.
- :func:`evaluate`: one verdict per control tick from the freshness of the inputs.
- :func:`setpoint_problem`: the last gate before a setpoint goes to the autopilot.

The daemon, not the autopilot, owns these rules, because MAVSDK re-sends the last offboard
setpoint by itself: a stalled daemon would otherwise keep the vehicle on an old command forever.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightd.geometry import quaternion as quat


@dataclass(frozen=True)
class Geofence:
    """Axis-aligned box, ENU metres: ``min_m`` (3,) and ``max_m`` (3,)."""

    min_m: np.ndarray
    max_m: np.ndarray

    def __post_init__(self) -> None:
        # the bounds as float triples, for the per-tick forms below
        object.__setattr__(self, "_lo", tuple(float(x) for x in np.asarray(self.min_m, dtype=float)))
        object.__setattr__(self, "_hi", tuple(float(x) for x in np.asarray(self.max_m, dtype=float)))

    def clip(self, p_m) -> np.ndarray:
        """The point of the box nearest to ``p_m`` (identity inside)."""
        return np.minimum(np.maximum(np.asarray(p_m, dtype=float), self.min_m), self.max_m)

    def clip_xyz(self, p_m) -> tuple[float, float, float]:
        """:meth:`clip` on plain floats (3-tuple or array in)."""
        x, y, z = p_m.tolist() if isinstance(p_m, np.ndarray) else p_m
        (x0, y0, z0), (x1, y1, z1) = self._lo, self._hi
        return (min(max(x, x0), x1), min(max(y, y0), y1), min(max(z, z0), z1))

    def contains(self, p_m) -> bool:
        """Inside the box (bounds included); False for a non-finite point."""
        x, y, z = p_m.tolist() if isinstance(p_m, np.ndarray) else p_m
        (x0, y0, z0), (x1, y1, z1) = self._lo, self._hi
        # NaN fails every comparison, so it is never inside
        return x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1

    def violation(self, p_m) -> str:
        """Which side is crossed, as a sentence ('' inside)."""
        p = np.asarray(p_m, dtype=float)
        out = []
        for i, axis in enumerate("xyz"):
            if p[i] < self.min_m[i]:
                out.append(f"{axis}={p[i]:.2f} < {self.min_m[i]:g}")
            elif p[i] > self.max_m[i]:
                out.append(f"{axis}={p[i]:.2f} > {self.max_m[i]:g}")
        return ", ".join(out)


class LoopWatchdog:
    """Heartbeat of a periodic loop. ``budget_s``: the largest gap between beats that is still
    healthy. Read from another thread than the one that beats (float assignment is atomic)."""

    def __init__(self, budget_s: float):
        self.budget_s = float(budget_s)
        self.last_beat_s: float | None = None
        self.max_gap_s = 0.0

    def beat(self, now_s: float) -> None:
        if self.last_beat_s is not None:
            self.max_gap_s = max(self.max_gap_s, now_s - self.last_beat_s)
        self.last_beat_s = now_s

    def stalled(self, now_s: float) -> bool:
        """True once the loop has beaten at least once and then missed the budget."""
        return self.last_beat_s is not None and now_s - self.last_beat_s > self.budget_s

    def gap_s(self, now_s: float) -> float:
        return 0.0 if self.last_beat_s is None else now_s - self.last_beat_s


@dataclass(frozen=True)
class Verdict:
    """``failsafe``: reason to stop commanding and hand over to the autopilot ('' = none).
    ``target_lost``: hold position and face the target's last position."""

    failsafe: str = ""
    target_lost: bool = False


# The verdicts of a healthy tick, made once: a Verdict is immutable, so every tick may share them.
_FLY = Verdict()
_HOLD_TARGET_LOST = Verdict(target_lost=True)


def evaluate(
    *,
    self_age_s: float,
    target_age_s: float,
    position_m,
    mocap_timeout_s: float,
    target_timeout_s: float,
    fence: Geofence,
) -> Verdict:
    """Verdict for one tick of a flying vehicle.

    Stale or missing own mocap beyond its timeout, or the vehicle outside the geofence, is a
    failsafe; a stale target only means 'hold and keep facing where it was'.
    """
    if not self_age_s <= mocap_timeout_s:  # also catches NaN and inf
        return Verdict(failsafe=f"mocap of self stale ({self_age_s:.2f} s > {mocap_timeout_s:g} s)")
    if position_m is None or not fence.contains(position_m):
        where = "unknown" if position_m is None else fence.violation(position_m)
        return Verdict(failsafe=f"vehicle outside the geofence ({where})")
    return _FLY if target_age_s <= target_timeout_s else _HOLD_TARGET_LOST


def tilt_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> float:
    """Total tilt (deg, 0..180) of the attitude with Z-Y-X Euler angles ``roll_deg``,
    ``pitch_deg``, ``yaw_deg``: the angle between the body z axis and the world z axis.

    The same in NED/FRD as in ENU/FLU (both axes flip together), so the autopilot's angles
    can be given as they are sent. Roll and pitch compose: 35 deg of each is 47.9 deg of tilt.
    """
    q = quat.from_euler_zyx_wxyz(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    bx, by, bz = quat.body_z_wxyz(q)
    # atan2, not acos(bz): acos loses half the digits near level
    return math.degrees(math.atan2(math.sqrt(bx * bx + by * by), bz))


def setpoint_problem(
    roll_deg: float, pitch_deg: float, yaw_deg: float, thrust_norm: float, max_tilt_deg: float
) -> str:
    """Why the setpoint (the autopilot's Euler angles, deg, and thrust 0..1) must not go out,
    or '' when it may: non-finite values, thrust outside 0..1, or a total tilt
    (:func:`tilt_deg`) beyond ``max_tilt_deg``.

    The bound a user sets is the total tilt, and the control step keeps to it by construction
    (see :mod:`flightd.vehicle.control_step`), so nothing here limits a setpoint: one refused
    is a fault (a non-finite input, a bug), and the gate trips the failsafe instead of flying it.
    """
    vals = (roll_deg, pitch_deg, yaw_deg, thrust_norm)
    if not all(map(math.isfinite, vals)):
        return f"non-finite setpoint {vals}"
    if not 0.0 <= thrust_norm <= 1.0:
        return f"thrust {thrust_norm:g} outside 0..1"
    tilt = tilt_deg(roll_deg, pitch_deg, yaw_deg)
    if tilt > max_tilt_deg + 1e-6:
        return f"tilt {tilt:.1f} deg (roll {roll_deg:.1f}, pitch {pitch_deg:.1f}) beyond {max_tilt_deg:g} deg"
    return ""
