"""Ground targets for the simulators: pure and deterministic in time, safe on any thread (the
simulator's loop thread asks them).

Every target has ``pose_at(t_s) -> (p_m (3,), v_m_s (3,), yaw_rad)``: ENU position [m] (z is the
ground height of the target, 0 by default), ENU velocity [m/s] and heading (ENU yaw, rad, from
east counter-clockwise). The same ``t_s`` always gives the same pose, in any call order.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np


def point3(value, what: str) -> np.ndarray:
    """(x, y[, z]) finite → (3,) float; ValueError naming ``what``."""
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not a list of numbers: {value!r}") from exc
    if arr.size not in (2, 3):
        raise ValueError(f"{what} must have 2 or 3 components (x, y[, z]), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} is not finite: {arr.tolist()}")
    return np.array([arr[0], arr[1], arr[2] if arr.size == 3 else 0.0])


def _number(value, what: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number (got {value!r})")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite (got {v})")
    if positive and not v > 0:
        raise ValueError(f"{what} must be positive (got {v})")
    if nonneg and v < 0:
        raise ValueError(f"{what} must not be negative (got {v})")
    return v


def _time(t_s) -> float:
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"time must be finite (got {t_s!r})")
    return t


class StaticTarget:
    """A target that stands still at ``p_m`` (ENU, m) facing ``yaw_rad``."""

    def __init__(self, p_m, yaw_rad: float = 0.0):
        self.p_m = point3(p_m, "target position")
        self.yaw_rad = _number(yaw_rad, "target yaw_rad")

    def pose_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        _time(t_s)
        return self.p_m.copy(), np.zeros(3), self.yaw_rad


class WaypointTarget:
    """Straight segments between waypoints at constant speed per segment.

    waypoints_m: (k >= 2, 2|3) ENU metres. speeds_m_s: one speed for all segments or one per
    segment (k - 1, or k with ``loop``, where the last segment returns to the first waypoint).
    With ``loop``, a last waypoint equal to the first is the closed form of the same path (k - 1
    segments, no repeated closing segment).
    The target waits at the first waypoint until ``start_time_s``; without ``loop`` it stops at the
    last waypoint (velocity 0, heading of the last segment); with ``loop`` it goes round for ever.
    """

    def __init__(self, waypoints_m, speeds_m_s, loop: bool = False, start_time_s: float = 0.0):
        if isinstance(waypoints_m, (str, bytes)) or not isinstance(waypoints_m, (Sequence, np.ndarray)):
            raise ValueError(f"waypoints_m must be a list of points (got {waypoints_m!r})")
        pts = [point3(w, f"waypoints_m[{i}]") for i, w in enumerate(waypoints_m)]
        if len(pts) < 2:
            raise ValueError(f"waypoints_m needs at least 2 points (got {len(pts)})")
        if not isinstance(loop, bool):
            raise ValueError(f"loop must be true or false (got {loop!r})")
        self.loop = loop
        self.start_time_s = _number(start_time_s, "start_time_s")
        if loop and not (len(pts) > 2 and np.allclose(pts[-1], pts[0], rtol=0.0, atol=1e-9)):
            pts.append(pts[0])
        self.points_m = np.array(pts)
        nseg = len(pts) - 1
        if isinstance(speeds_m_s, (Sequence, np.ndarray)) and not isinstance(speeds_m_s, str):
            sp = [_number(s, f"speeds_m_s[{i}]", positive=True) for i, s in enumerate(speeds_m_s)]
            if len(sp) != nseg:
                raise ValueError(f"speeds_m_s has {len(sp)} values for {nseg} segments")
        else:
            sp = [_number(speeds_m_s, "speeds_m_s", positive=True)] * nseg
        self.speeds_m_s = np.array(sp)
        seg = np.diff(self.points_m, axis=0)
        self._len_m = np.linalg.norm(seg, axis=1)
        if np.any(self._len_m < 1e-9):
            raise ValueError("waypoints_m has two equal consecutive points (zero-length segment)")
        self._dir = seg / self._len_m[:, None]
        self._dur_s = self._len_m / self.speeds_m_s
        self._t0_s = self.start_time_s + np.concatenate(([0.0], np.cumsum(self._dur_s)))
        self._yaw = np.arctan2(self._dir[:, 1], self._dir[:, 0])

    @property
    def lap_time_s(self) -> float:
        """Time to travel all segments once [s]."""
        return float(self._t0_s[-1] - self._t0_s[0])

    def pose_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        t = _time(t_s)
        if t <= self.start_time_s:
            return self.points_m[0].copy(), np.zeros(3), float(self._yaw[0])
        if self.loop:
            t = self.start_time_s + (t - self.start_time_s) % self.lap_time_s
        elif t >= self._t0_s[-1]:
            return self.points_m[-1].copy(), np.zeros(3), float(self._yaw[-1])
        k = int(np.searchsorted(self._t0_s, t, side="right") - 1)
        k = min(max(k, 0), len(self._dur_s) - 1)
        s = (t - self._t0_s[k]) * self.speeds_m_s[k]
        p = self.points_m[k] + self._dir[k] * s
        return p, self._dir[k] * self.speeds_m_s[k], float(self._yaw[k])


class RandomWalkTarget:
    """A ground vehicle wandering at constant speed with a bounded, randomly changing turn rate.

    seed: RNG seed. speed_m_s: constant ground speed. max_turn_rate_rad_s: bound of |yaw rate|.
    bounds_m: ((x_min, x_max), (y_min, y_max)) ENU metres; near a boundary the target turns back
    towards the centre at the maximum rate, and it is never placed outside. A new turn rate is
    drawn uniformly every ``segment_s``. The path is integrated from t = 0 with a fixed step
    ``step_s`` and cached, so ``pose_at`` is deterministic in t (linear between samples).
    """

    def __init__(
        self,
        seed: int,
        speed_m_s: float,
        max_turn_rate_rad_s: float,
        bounds_m,
        start_m=None,
        heading_rad: float = 0.0,
        segment_s: float = 2.0,
        step_s: float = 0.02,
    ):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer (got {seed!r})")
        self.speed_m_s = _number(speed_m_s, "speed_m_s", nonneg=True)
        self.max_turn_rate_rad_s = _number(max_turn_rate_rad_s, "max_turn_rate_rad_s", nonneg=True)
        try:
            b = np.asarray(bounds_m, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bounds_m must be [[x_min, x_max], [y_min, y_max]] (got {bounds_m!r})") from exc
        if b.shape != (2, 2) or not np.all(np.isfinite(b)) or not np.all(b[:, 1] > b[:, 0]):
            raise ValueError(
                f"bounds_m must be [[x_min, x_max], [y_min, y_max]] with min < max (got {bounds_m!r})"
            )
        self.bounds_m = b
        centre = b.mean(axis=1)
        p0 = point3(start_m if start_m is not None else centre, "start_m")
        if not (b[0, 0] <= p0[0] <= b[0, 1] and b[1, 0] <= p0[1] <= b[1, 1]):
            raise ValueError(f"start_m {p0[:2].tolist()} is outside bounds_m {b.tolist()}")
        self.heading_rad = _number(heading_rad, "heading_rad")
        self.segment_s = _number(segment_s, "segment_s", positive=True)
        self.step_s = _number(step_s, "step_s", positive=True)
        self._rng = np.random.default_rng(seed)
        self._p = [p0]
        self._yaw = [self.heading_rad]
        self._rate = 0.0
        # turning radius decides how early the target must turn back at a boundary
        turn_radius_m = self.speed_m_s / self.max_turn_rate_rad_s if self.max_turn_rate_rad_s > 0 else 0.0
        self._margin_m = 2.0 * turn_radius_m
        self._centre = centre

    def _extend(self, k_needed: int) -> None:
        steps_per_segment = max(1, round(self.segment_s / self.step_s))
        b, dt = self.bounds_m, self.step_s
        while len(self._p) <= k_needed:
            k = len(self._p) - 1
            if k % steps_per_segment == 0:
                self._rate = float(self._rng.uniform(-1.0, 1.0)) * self.max_turn_rate_rad_s
            p, yaw = self._p[-1], self._yaw[-1]
            rate = self._rate
            near = (
                p[0] - b[0, 0] < self._margin_m
                or b[0, 1] - p[0] < self._margin_m
                or p[1] - b[1, 0] < self._margin_m
                or b[1, 1] - p[1] < self._margin_m
            )
            if near:
                to_c = math.atan2(self._centre[1] - p[1], self._centre[0] - p[0])
                err = (to_c - yaw + math.pi) % (2 * math.pi) - math.pi
                if abs(err) > 1e-3:
                    rate = math.copysign(min(self.max_turn_rate_rad_s, abs(err) / dt), err)
                else:
                    rate = 0.0
            yaw_new = yaw + rate * dt
            ym = 0.5 * (yaw + yaw_new)
            q = p + self.speed_m_s * dt * np.array([math.cos(ym), math.sin(ym), 0.0])
            q[0] = min(max(q[0], b[0, 0]), b[0, 1])
            q[1] = min(max(q[1], b[1, 0]), b[1, 1])
            self._p.append(q)
            self._yaw.append(yaw_new)

    def pose_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        t = max(0.0, _time(t_s))
        u = t / self.step_s
        k = math.floor(u)
        self._extend(k + 1)
        a = u - k
        p0, p1 = self._p[k], self._p[k + 1]
        p = p0 + a * (p1 - p0)
        v = (p1 - p0) / self.step_s
        yaw = self._yaw[k] + a * (self._yaw[k + 1] - self._yaw[k])
        return p, v, float((yaw + math.pi) % (2 * math.pi) - math.pi)


_KEYS = {
    "static": ({"position_m"}, {"yaw_rad"}),
    "waypoints": ({"waypoints_m", "speed_m_s"}, {"loop", "start_time_s"}),
    "random_walk": (
        {"seed", "speed_m_s", "max_turn_rate_rad_s", "bounds_m"},
        {"start_m", "heading_rad", "segment_s", "step_s"},
    ),
}


def target_from_config(cfg: Mapping):
    """Build a target from ``{"kind": "static"|"waypoints"|"random_walk", ...}``.

    static: position_m, [yaw_rad]. waypoints: waypoints_m, speed_m_s (number or list), [loop,
    start_time_s]. random_walk: seed, speed_m_s, max_turn_rate_rad_s, bounds_m, [start_m,
    heading_rad, segment_s, step_s]. Raises ValueError naming the missing, unknown or bad key.
    """
    if not isinstance(cfg, Mapping):
        raise ValueError(f"target config must be a mapping (got {type(cfg).__name__})")
    kind = cfg.get("kind")
    if kind not in _KEYS:
        raise ValueError(f"target.kind must be one of {sorted(_KEYS)} (got {kind!r})")
    required, optional = _KEYS[kind]
    keys = set(cfg) - {"kind"}
    missing = sorted(required - keys)
    if missing:
        raise ValueError(f"target ({kind}): missing key(s) {', '.join(missing)}")
    unknown = sorted(keys - required - optional)
    if unknown:
        raise ValueError(f"target ({kind}): unknown key(s) {', '.join(map(str, unknown))}")
    try:
        if kind == "static":
            return StaticTarget(cfg["position_m"], cfg.get("yaw_rad", 0.0))
        if kind == "waypoints":
            return WaypointTarget(
                cfg["waypoints_m"], cfg["speed_m_s"], cfg.get("loop", False), cfg.get("start_time_s", 0.0)
            )
        return RandomWalkTarget(
            cfg["seed"],
            cfg["speed_m_s"],
            cfg["max_turn_rate_rad_s"],
            cfg["bounds_m"],
            start_m=cfg.get("start_m"),
            heading_rad=cfg.get("heading_rad", 0.0),
            segment_s=cfg.get("segment_s", 2.0),
            step_s=cfg.get("step_s", 0.02),
        )
    except ValueError as exc:
        raise ValueError(f"target ({kind}): {exc}") from exc
