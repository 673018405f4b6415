"""Disturbances for the simulators: pushes (paper 6.3, "pushed by hand") and gusts. Pure, on the
simulator's loop thread (or the lockstep simulator's).

A :class:`Push` acts once, at ``t_s``, on one vehicle: a displacement (the vehicle is moved by
``displacement_m``, ENU metres, velocity kept) and/or an impulse (its velocity changes by
``impulse_n_s / mass``, ENU N s). With ``duration_s`` > 0 the displacement is a drag, as by a
hand: over ``[t_s, t_s + duration_s)`` the vehicle's horizontal velocity is the hand's, which
starts and ends at rest (:func:`drag_speed_factor`), so the vehicle covers the displacement
in that time and a mocap system sees it move, never jump. Only the full-stack simulator drags;
the lockstep simulators move the vehicle at ``t_s`` at once.

A :class:`Gust` is a constant ENU force [N] on one vehicle (or on all when ``vehicle_id`` is
None) during ``[t_start_s, t_start_s + duration_s)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sim.target import point3


def _finite(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number (got {value!r})")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite (got {v})")
    return v


def _vehicle(value, what: str, allow_none: bool) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what} must be an integer vehicle id (got {value!r})")
    return int(value)


@dataclass(frozen=True)
class Push:
    """One-off push of ``vehicle_id`` at ``t_s``: displacement [m] and/or impulse [N s], ENU.

    Or, as a hand pulls a drone towards its neighbour (paper 6.3), ``distance_m`` [m] along the
    horizontal direction to vehicle ``towards_vehicle_id`` at that instant (see
    :meth:`displacement_towards`).
    """

    t_s: float
    vehicle_id: int
    displacement_m: np.ndarray | None = None
    impulse_n_s: np.ndarray | None = None
    towards_vehicle_id: int | None = None
    distance_m: float | None = None
    #: 0: the displacement at once; > 0 [s]: dragged over this long (full-stack simulator)
    duration_s: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "t_s", _finite(self.t_s, "push t_s"))
        dur = _finite(self.duration_s, "push duration_s")
        if not 0.0 <= dur <= 10.0:
            raise ValueError(f"push duration_s must be in [0, 10] s (got {dur:g})")
        object.__setattr__(self, "duration_s", dur)
        object.__setattr__(self, "vehicle_id", _vehicle(self.vehicle_id, "push vehicle_id", False))
        towards = self.towards_vehicle_id is not None or self.distance_m is not None
        if self.displacement_m is None and self.impulse_n_s is None and not towards:
            raise ValueError("push needs displacement_m, impulse_n_s, or towards_vehicle_id with distance_m")
        if towards:
            if self.towards_vehicle_id is None or self.distance_m is None:
                raise ValueError("push towards a vehicle needs both towards_vehicle_id and distance_m")
            tv = _vehicle(self.towards_vehicle_id, "push towards_vehicle_id", False)
            if tv == self.vehicle_id:
                raise ValueError(f"push towards_vehicle_id must name another vehicle (got {tv})")
            object.__setattr__(self, "towards_vehicle_id", tv)
            object.__setattr__(self, "distance_m", _finite(self.distance_m, "push distance_m"))
        if self.displacement_m is not None:
            object.__setattr__(self, "displacement_m", point3(self.displacement_m, "push displacement_m"))
        if self.impulse_n_s is not None:
            object.__setattr__(self, "impulse_n_s", point3(self.impulse_n_s, "push impulse_n_s"))

    def displacement_towards(self, own_p_m, other_p_m) -> np.ndarray:
        """(3,) ENU displacement of ``distance_m`` horizontally towards ``other_p_m`` (zero when
        the two are within 1 mm horizontally, or for a push that is not of this kind)."""
        if self.distance_m is None:
            return np.zeros(3)
        d = np.asarray(other_p_m, dtype=float)[:2] - np.asarray(own_p_m, dtype=float)[:2]
        n = float(np.hypot(d[0], d[1]))
        if n < 1e-3:
            return np.zeros(3)
        return np.array([d[0] / n * self.distance_m, d[1] / n * self.distance_m, 0.0])


@dataclass(frozen=True)
class Gust:
    """Constant ENU force ``force_n`` [N] during ``[t_start_s, t_start_s + duration_s)``."""

    t_start_s: float
    duration_s: float
    force_n: np.ndarray
    vehicle_id: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "t_start_s", _finite(self.t_start_s, "gust t_start_s"))
        d = _finite(self.duration_s, "gust duration_s")
        if not d > 0:
            raise ValueError(f"gust duration_s must be positive (got {d})")
        object.__setattr__(self, "duration_s", d)
        object.__setattr__(self, "force_n", point3(self.force_n, "gust force_n"))
        object.__setattr__(self, "vehicle_id", _vehicle(self.vehicle_id, "gust vehicle_id", True))

    def active(self, t_s: float) -> bool:
        return self.t_start_s <= t_s < self.t_start_s + self.duration_s


def drag_speed_factor(tau: float) -> float:
    """The hand's speed during a drag, per unit of displacement and of 1 / duration, at the
    drag's fraction of time ``tau``: ``1 - cos(2 pi tau)`` on [0, 1] (0 outside), which starts
    and ends at rest and integrates to 1 over the drag (peak 2: twice the mean speed)."""
    if not 0.0 <= tau < 1.0:
        return 0.0
    return 1.0 - math.cos(2.0 * math.pi * tau)


class DisturbanceSchedule:
    """Pushes and gusts, queried per time step.

    ``pushes_between(t0, t1)`` returns the pushes with ``t0 <= t_s < t1`` (half-open, so stepping
    through time with consecutive intervals fires each push exactly once). ``gust_force_n(t,
    vehicle_ids)`` gives the summed gust force on each vehicle, shape (n, 3), ENU newtons.
    """

    def __init__(self, items: Iterable[Push | Gust] = ()):
        self.pushes: list[Push] = []
        self.gusts: list[Gust] = []
        for it in items:
            if isinstance(it, Push):
                self.pushes.append(it)
            elif isinstance(it, Gust):
                self.gusts.append(it)
            else:
                raise ValueError(f"not a disturbance: {it!r}")
        self.pushes.sort(key=lambda p: p.t_s)

    def __bool__(self) -> bool:
        return bool(self.pushes or self.gusts)

    def pushes_between(self, t0_s: float, t1_s: float) -> list[Push]:
        return [p for p in self.pushes if t0_s <= p.t_s < t1_s]

    def drags_at(self, t_s: float, dt_s: float) -> list[tuple[Push, float]]:
        """The drags (pushes with a duration and a displacement) that hold a vehicle during the
        step starting at ``t_s``, each with :func:`drag_speed_factor` there; a drag is listed
        once more in the step after its end, with factor 0: the hand lets go at rest."""
        out = []
        for p in self.pushes:
            if p.duration_s > 0 and (p.displacement_m is not None or p.distance_m is not None):
                if p.t_s <= t_s < p.t_s + p.duration_s + dt_s:
                    out.append((p, drag_speed_factor((t_s - p.t_s) / p.duration_s)))
        return out

    def gust_force_n(self, t_s: float, vehicle_ids: Sequence[int]) -> np.ndarray:
        out = np.zeros((len(vehicle_ids), 3))
        for g in self.gusts:
            if not g.active(t_s):
                continue
            if g.vehicle_id is None:
                out += g.force_n
            else:
                for k, vid in enumerate(vehicle_ids):
                    if vid == g.vehicle_id:
                        out[k] += g.force_n
        return out

    def force_at(self, t_s: float, vehicle_id: int) -> np.ndarray:
        """Summed gust force on one vehicle at ``t_s``, ENU newtons, shape (3,)."""
        return self.gust_force_n(t_s, [vehicle_id])[0]

    def gust_changes_s(self) -> list[float]:
        """Times at which the total gust force can change (starts and ends), sorted."""
        return sorted({g.t_start_s for g in self.gusts} | {g.t_start_s + g.duration_s for g in self.gusts})


_PUSH_KEYS = {
    "kind",
    "t_s",
    "vehicle_id",
    "displacement_m",
    "impulse_n_s",
    "towards_vehicle_id",
    "distance_m",
    "duration_s",
}
_GUST_KEYS = {"kind", "t_start_s", "duration_s", "force_n", "vehicle_id"}


def disturbances_from_config(items: Sequence[Mapping]) -> DisturbanceSchedule:
    """Build a schedule from ``[{"kind": "push"|"gust", ...}, ...]``.

    push: t_s, vehicle_id, displacement_m and/or impulse_n_s. gust: t_start_s, duration_s,
    force_n, [vehicle_id]. Raises ValueError naming the entry index and the bad key.
    """
    if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, Sequence):
        raise ValueError(f"disturbances must be a list (got {type(items).__name__})")
    out: list[Push | Gust] = []
    for i, d in enumerate(items):
        where = f"disturbances[{i}]"
        if not isinstance(d, Mapping):
            raise ValueError(f"{where} must be a mapping (got {type(d).__name__})")
        kind = d.get("kind")
        if kind == "push":
            allowed, required = _PUSH_KEYS, ("t_s", "vehicle_id")
        elif kind == "gust":
            allowed, required = _GUST_KEYS, ("t_start_s", "duration_s", "force_n")
        else:
            raise ValueError(f"{where}.kind must be 'push' or 'gust' (got {kind!r})")
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise ValueError(f"{where} ({kind}): unknown key(s) {', '.join(map(str, unknown))}")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"{where} ({kind}): missing key(s) {', '.join(missing)}")
        try:
            if kind == "push":
                out.append(
                    Push(
                        d["t_s"],
                        d["vehicle_id"],
                        d.get("displacement_m"),
                        d.get("impulse_n_s"),
                        d.get("towards_vehicle_id"),
                        d.get("distance_m"),
                        d.get("duration_s", 0.0),
                    )
                )
            else:
                out.append(Gust(d["t_start_s"], d["duration_s"], d["force_n"], d.get("vehicle_id")))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from exc
    return DisturbanceSchedule(out)
