"""Mission metrics from ground truth: settling, formation accuracy, separation, heading, circling.

Pure numpy, no I/O, on the caller's thread (``flightd sim``'s main thread after the run). Input
is a :class:`Trajectories` (every body sampled on one time grid, ENU); :func:`compute_metrics`
returns the dict written to ``metrics.json``.

Definitions (all horizontal, as the planner works in the plane, except separation):

- target distance error of vehicle i: ``| |p_i - p_T|_xy - d_iT |``;
- spacing error: vehicles sorted by their bearing around the target, the largest deviation of a
  gap between angular neighbours from ``2π/n`` (degrees);
- the formation is *within tolerance* at a sample when every target distance error is at most
  ``settle_distance_tol_m`` and the spacing error at most ``settle_spacing_tol_deg``;
- ``window_s``: ``[start, end]`` of the evaluation window in truth time (s); the surround
  phase, from the start of tracking (plus the scenario's ``start_after_track_s``) to the land
  command;
- ``settle_time_s``: the first time of the evaluation window after which the formation stays
  within tolerance up to the window's end (``None`` if never);
- pair distance: desired ``2 r sin(π k/n)`` for vehicles k places apart in angular order;
- ``min_separation_m``: smallest 3-D distance between two vehicles over the whole record;
- ``collisions``: number of times two vehicles come closer than ``collision_distance_m``
  (entering contact counts once), plus crashes reported by the simulator;
- heading error: angle between the body x axis (projected on the plane) and the bearing to the
  target;
- circling rate: mean over vehicles of the unwrapped bearing change around the target per second
  over the settled part of the window;
- altitude error (when the formation's altitude z_d is given): ``|z_i - z_d|`` over the settled
  part of the window, its largest value and RMS over every vehicle (the criterion
  ``altitude_error_max_m`` bounds the largest).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class Trajectories:
    """``t_s`` (T,); ``positions_m[id]`` (T, 3) ENU; ``attitudes[id]`` (T, 4) [w,x,y,z] FLU→ENU;
    ``target_m`` (T, 3) ENU. Vehicle ids are ints."""

    t_s: np.ndarray
    positions_m: dict[int, np.ndarray]
    attitudes: dict[int, np.ndarray]
    target_m: np.ndarray

    @property
    def vehicle_ids(self) -> list[int]:
        return sorted(self.positions_m)


@dataclass(frozen=True)
class Criteria:
    """Thresholds a mission must meet (written into metrics.json as they were used)."""

    target_distance_rms_max_m: float = 0.15
    spacing_tol_deg: float = 10.0
    heading_error_max_deg: float = 15.0
    settle_distance_tol_m: float = 0.25
    settle_spacing_tol_deg: float = 10.0
    max_settle_time_s: float | None = None
    circling_rate_tol_frac: float | None = None
    collision_distance_m: float = 0.35
    altitude_error_max_m: float | None = None


@dataclass(frozen=True)
class FormationSpec:
    """What the formation should be: radius d_iT (m), commanded rate (rad/s, signed), c (m),
    altitude z_d (m, ENU; None: not evaluated)."""

    target_distance_m: float
    circling_rate_cmd_rad_s: float
    safety_distance_m: float
    altitude_m: float | None = None


def bearings_rad(traj: Trajectories) -> np.ndarray:
    """(n, T) bearing of each vehicle seen from the target, ENU, rad in (-π, π]."""
    return np.stack(
        [
            np.arctan2(
                traj.positions_m[i][:, 1] - traj.target_m[:, 1],
                traj.positions_m[i][:, 0] - traj.target_m[:, 0],
            )
            for i in traj.vehicle_ids
        ]
    )


def target_distances_m(traj: Trajectories) -> np.ndarray:
    """(n, T) horizontal distance of each vehicle to the target."""
    return np.stack(
        [np.hypot(*(traj.positions_m[i][:, :2] - traj.target_m[:, :2]).T) for i in traj.vehicle_ids]
    )


def spacing_error_deg(bearings: np.ndarray) -> np.ndarray:
    """(T,) largest deviation of the angular gaps between neighbours from 2π/n, degrees."""
    n = bearings.shape[0]
    if n < 2:
        return np.zeros(bearings.shape[1])
    s = np.sort(bearings, axis=0)
    gaps = np.diff(np.vstack([s, s[:1] + 2 * math.pi]), axis=0)
    return np.degrees(np.max(np.abs(gaps - 2 * math.pi / n), axis=0))


def pair_distance_errors_m(traj: Trajectories, radius_m: float) -> np.ndarray:
    """(pairs, T) |d_ij - 2 r sin(π k/n)|, k = places apart in angular order at each sample."""
    ids = traj.vehicle_ids
    n = len(ids)
    if n < 2:
        return np.zeros((0, len(traj.t_s)))
    b = bearings_rad(traj)
    rank = np.argsort(np.argsort(b, axis=0), axis=0)  # angular order of each vehicle per sample
    out = []
    for a in range(n):
        for c in range(a + 1, n):
            d = np.linalg.norm(traj.positions_m[ids[a]][:, :2] - traj.positions_m[ids[c]][:, :2], axis=1)
            k = np.abs(rank[a] - rank[c])
            k = np.minimum(k, n - k)
            out.append(np.abs(d - 2 * radius_m * np.sin(math.pi * k / n)))
    return np.array(out)


def min_separation_m(traj: Trajectories) -> float:
    """Smallest 3-D distance between any two vehicles over the record (inf for one vehicle)."""
    ids = traj.vehicle_ids
    best = math.inf
    for a in range(len(ids)):
        for c in range(a + 1, len(ids)):
            d = np.linalg.norm(traj.positions_m[ids[a]] - traj.positions_m[ids[c]], axis=1)
            best = min(best, float(np.min(d)))
    return best


def contact_events(traj: Trajectories, collision_distance_m: float) -> int:
    """Number of times any pair enters contact (separation below ``collision_distance_m``)."""
    ids = traj.vehicle_ids
    events = 0
    for a in range(len(ids)):
        for c in range(a + 1, len(ids)):
            close = (
                np.linalg.norm(traj.positions_m[ids[a]] - traj.positions_m[ids[c]], axis=1)
                < collision_distance_m
            )
            events += int(close[0]) + int(np.count_nonzero(close[1:] & ~close[:-1]))
    return events


def heading_errors_deg(traj: Trajectories) -> np.ndarray:
    """(n, T) angle between each vehicle's body x axis (horizontal) and its bearing to the target."""
    out = []
    for i in traj.vehicle_ids:
        q = traj.attitudes[i]
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        fx = 1 - 2 * (y * y + z * z)  # first column of R(q)
        fy = 2 * (x * y + w * z)
        heading = np.arctan2(fy, fx)
        d = traj.target_m[:, :2] - traj.positions_m[i][:, :2]
        bearing = np.arctan2(d[:, 1], d[:, 0])
        err = (heading - bearing + math.pi) % (2 * math.pi) - math.pi
        out.append(np.degrees(np.abs(err)))
    return np.array(out)


def settle_index(within: np.ndarray) -> int | None:
    """Index of the first sample after which ``within`` stays True to the end, None if never."""
    if within.size == 0 or not within[-1]:
        return None
    bad = np.flatnonzero(~within)
    return 0 if bad.size == 0 else int(bad[-1] + 1)


def count_bound_violations(
    forces_n: np.ndarray, mass_kg: float, fxy_max_n: float, fz_dev_max_n: float, gravity_m_s2: float
) -> int:
    """Setpoint forces (K, 3) outside the controller's cylinder ``|F_xy| <= fxy_max``,
    ``|F_z - m g| <= fz_dev_max`` (relative tolerance 1e-6 for float rounding)."""
    if forces_n.size == 0:
        return 0
    fxy = np.hypot(forces_n[:, 0], forces_n[:, 1])
    fz = np.abs(forces_n[:, 2] - mass_kg * gravity_m_s2)
    bad = (
        (fxy > fxy_max_n * (1 + 1e-6))
        | (fz > fz_dev_max_n * (1 + 1e-6))
        | ~np.all(np.isfinite(forces_n), axis=1)
    )
    return int(np.count_nonzero(bad))


@dataclass
class Window:
    """Evaluation window [start_s, end_s] (the surround phase)."""

    start_s: float
    end_s: float


def compute_metrics(
    traj: Trajectories,
    spec: FormationSpec,
    criteria: Criteria,
    *,
    window: Window | None = None,
    scenario: str = "",
    control_bound_violations: int = 0,
    crashes: int = 0,
    extra: Mapping | None = None,
) -> dict:
    """Every metric of ``metrics.json`` and ``passed``. See the module docstring."""
    t = traj.t_s
    n = len(traj.vehicle_ids)
    if window is None:
        window = Window(float(t[0]), float(t[-1]))
    sel = (t >= window.start_s) & (t <= window.end_s)
    w = Trajectories(
        t[sel],
        {i: p[sel] for i, p in traj.positions_m.items()},
        {i: q[sel] for i, q in traj.attitudes.items()},
        traj.target_m[sel],
    )
    r = spec.target_distance_m
    dist_err = np.abs(target_distances_m(w) - r) if w.t_s.size else np.zeros((n, 0))
    spacing = spacing_error_deg(bearings_rad(w)) if w.t_s.size else np.zeros(0)
    within = np.all(dist_err <= criteria.settle_distance_tol_m, axis=0) & (
        spacing <= criteria.settle_spacing_tol_deg
    )
    k0 = settle_index(within)
    result: dict = {
        "scenario": scenario,
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "window_s": [float(window.start_s), float(window.end_s)],
        "vehicles": n,
        "settle_time_s": None,
        "target_distance_rms_m": None,
        "pair_distance_rms_m": None,
        "spacing_error_max_deg": None,
        "min_separation_m": min_separation_m(traj),
        "max_heading_error_deg": None,
        "circling_rate_rad_s": None,
        "circling_rate_cmd_rad_s": spec.circling_rate_cmd_rad_s,
        "altitude_error_max_m": None,
        "altitude_error_rms_m": None,
        "control_bound_violations": int(control_bound_violations),
        "collisions": contact_events(traj, criteria.collision_distance_m) + int(crashes),
        "criteria": {**asdict(criteria), "safety_distance_m": spec.safety_distance_m},
        "passed": False,
        "failures": [],
    }
    if extra:
        result.update(extra)
    if k0 is not None and w.t_s.size - k0 >= 2:
        result["settle_time_s"] = float(w.t_s[k0] - window.start_s)
        after = slice(k0, None)
        result["target_distance_rms_m"] = float(np.sqrt(np.mean(dist_err[:, after] ** 2)))
        pe = pair_distance_errors_m(w, r)[:, after]
        result["pair_distance_rms_m"] = float(np.sqrt(np.mean(pe**2))) if pe.size else 0.0
        result["spacing_error_max_deg"] = float(np.max(spacing[after]))
        result["max_heading_error_deg"] = float(np.max(heading_errors_deg(w)[:, after]))
        b = np.unwrap(bearings_rad(w)[:, after], axis=1)
        span = float(w.t_s[-1] - w.t_s[k0])
        if span > 0:
            result["circling_rate_rad_s"] = float(np.mean((b[:, -1] - b[:, 0]) / span))
        if spec.altitude_m is not None:
            ez = np.stack([w.positions_m[i][k0:, 2] - spec.altitude_m for i in w.vehicle_ids])
            result["altitude_error_max_m"] = float(np.max(np.abs(ez)))
            result["altitude_error_rms_m"] = float(np.sqrt(np.mean(ez**2)))
    result["failures"] = _failures(result, criteria, spec)
    result["passed"] = not result["failures"]
    return result


def _failures(m: dict, c: Criteria, spec: FormationSpec) -> list[str]:
    f: list[str] = []
    if m["settle_time_s"] is None:
        return ["formation never settled within tolerance", *_safety_failures(m, spec)]
    if c.max_settle_time_s is not None and m["settle_time_s"] > c.max_settle_time_s:
        f.append(f"settle time {m['settle_time_s']:.1f} s > {c.max_settle_time_s:g} s")
    if m["target_distance_rms_m"] > c.target_distance_rms_max_m:
        f.append(
            f"target distance RMS {m['target_distance_rms_m']:.3f} m > {c.target_distance_rms_max_m:g} m"
        )
    if m["spacing_error_max_deg"] > c.spacing_tol_deg:
        f.append(f"spacing error {m['spacing_error_max_deg']:.1f} deg > {c.spacing_tol_deg:g} deg")
    if m["max_heading_error_deg"] > c.heading_error_max_deg:
        f.append(f"heading error {m['max_heading_error_deg']:.1f} deg > {c.heading_error_max_deg:g} deg")
    if c.circling_rate_tol_frac is not None and m["circling_rate_rad_s"] is not None:
        cmd = spec.circling_rate_cmd_rad_s
        if abs(m["circling_rate_rad_s"] - cmd) > c.circling_rate_tol_frac * abs(cmd):
            f.append(f"circling rate {m['circling_rate_rad_s']:.3f} rad/s vs {cmd:g} commanded")
    if c.altitude_error_max_m is not None and m["altitude_error_max_m"] is not None:
        if m["altitude_error_max_m"] > c.altitude_error_max_m:
            f.append(f"altitude error {m['altitude_error_max_m']:.3f} m > {c.altitude_error_max_m:g} m")
    return f + _safety_failures(m, spec)


def _safety_failures(m: dict, spec: FormationSpec) -> list[str]:
    f = []
    if not m["min_separation_m"] > spec.safety_distance_m:
        f.append(
            f"min separation {m['min_separation_m']:.3f} m <= safety distance {spec.safety_distance_m:g} m"
        )
    if m["control_bound_violations"]:
        f.append(f"{m['control_bound_violations']} setpoints outside the control bounds")
    if m["collisions"]:
        f.append(f"{m['collisions']} collisions")
    return f


@dataclass
class TruthTable:
    """Rows of truth.csv grouped per body: ``{body: (t_s (T,), xyz (T,3), q (T,4))}``."""

    bodies: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def trajectories_from_truth(
    table: TruthTable, vehicle_bodies: Mapping[int, str], target_body: str = "target"
) -> Trajectories:
    """Resample every body onto the target's time grid (linear, attitude nearest) as Trajectories."""
    t, tp, _ = table.bodies[target_body]
    pos, att = {}, {}
    for vid, body in vehicle_bodies.items():
        tb, pb, qb = table.bodies[body]
        pos[vid] = np.stack([np.interp(t, tb, pb[:, k]) for k in range(3)], axis=1)
        idx = np.clip(np.searchsorted(tb, t), 0, len(tb) - 1)
        att[vid] = qb[idx]
    return Trajectories(t, pos, att, tp)
