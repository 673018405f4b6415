"""Disturbances for the simulators: pushes (paper 6.3, "pushed by hand") and gusts. Pure.

A :class:`Push` acts once, at ``t_s``, on one vehicle: a displacement (the vehicle is moved by
``displacement_m``, ENU metres, velocity kept) and/or an impulse (its velocity changes by
``impulse_n_s / mass``, ENU N s). A :class:`Gust` is a constant ENU force [N] on one vehicle
(or on all when ``vehicle_id`` is None) during ``[t_start_s, t_start_s + duration_s)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np


def _vec3(value, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not a list of numbers: {value!r}") from exc
    if arr.size not in (2, 3):
        raise ValueError(f"{what} must have 2 or 3 components (x, y[, z]), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} is not finite: {arr.tolist()}")
    return np.array([arr[0], arr[1], arr[2] if arr.size == 3 else 0.0])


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
    """One-off push of ``vehicle_id`` at ``t_s``: displacement [m] and/or impulse [N s], ENU."""

    t_s: float
    vehicle_id: int
    displacement_m: np.ndarray | None = None
    impulse_n_s: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "t_s", _finite(self.t_s, "push t_s"))
        object.__setattr__(self, "vehicle_id", _vehicle(self.vehicle_id, "push vehicle_id", False))
        if self.displacement_m is None and self.impulse_n_s is None:
            raise ValueError("push needs displacement_m or impulse_n_s")
        if self.displacement_m is not None:
            object.__setattr__(self, "displacement_m", _vec3(self.displacement_m, "push displacement_m"))
        if self.impulse_n_s is not None:
            object.__setattr__(self, "impulse_n_s", _vec3(self.impulse_n_s, "push impulse_n_s"))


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
        object.__setattr__(self, "force_n", _vec3(self.force_n, "gust force_n"))
        object.__setattr__(self, "vehicle_id", _vehicle(self.vehicle_id, "gust vehicle_id", True))

    def active(self, t_s: float) -> bool:
        return self.t_start_s <= t_s < self.t_start_s + self.duration_s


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


_PUSH_KEYS = {"kind", "t_s", "vehicle_id", "displacement_m", "impulse_n_s"}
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
                out.append(Push(d["t_s"], d["vehicle_id"], d.get("displacement_m"), d.get("impulse_n_s")))
            else:
                out.append(Gust(d["t_start_s"], d["duration_s"], d["force_n"], d.get("vehicle_id")))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from exc
    return DisturbanceSchedule(out)
