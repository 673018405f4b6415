"""Distributed PSO surround planner (paper eqs. 21–25, errata as in docs/paper.md).

Pure, no I/O: the daemon's planner thread (:mod:`flightd.vehicle.planner_loop`) calls it once
per planning period; the lockstep simulator on its own thread.

Each vehicle runs one :class:`SurroundPlanner` and plans alone from the same information every
vehicle has (its own position, the live peers' positions, the target). Per planning step it
minimises, over a horizontal displacement ``h`` in the box ``|h_east|, |h_north| <= v_max T``::

    Λ_i(h) = ρ |‖p_T - x‖ - d_iT|                              (target distance, eq. 21)
           + Σ_{j ∈ ring neighbours} a_ij |‖p_j - x‖ - d_ij|     (polygon spacing, eq. 21)
           + λ ‖h - η_i‖                                         (tie-break, not in the paper)
           + Σ_{j ∈ every other vehicle and obstacle} κ a_ij max(0, s - ‖p_j - (p_i + h)‖)
                                                                 (collision hinge, not in the paper)

with ``x = p_i - η_i + h``, ``a_ij = 1 + exp((c - ‖p_j - p_i‖)/γ)``, ``d_ij = 2 d_iT sin(π/n)``
(ring neighbours are one slot apart), ``s = c + collision_margin_m`` and ``κ = collision_weight``.
``f = |.|`` throughout. Ring neighbours are the previous and next vehicle in the angular order
around the target (ties broken by vehicle id), so every vehicle derives the same slot order
from the same positions. ``η_i = ω_i t̂_i``, ``t̂_i`` the counter-clockwise unit tangent at p_i,
``ω_i = ω_step exp(-Σ_j |‖p_j - p_i‖ - d_ij| - |‖p_T - p_i‖ - d_iT|)`` (eq. 23, sum over ring
neighbours), ``ω_step = circling_rate_rad_s · d_iT · period_s`` (metres per planning step).

Output (eq. 25): ``p_d = [p_i + h*, z_d]``, ``v_d = [h*/T, 0]``, yaw facing the target from p_d.
All positions ENU metres, velocities m/s, angles rad. Pure numpy; see docs/planner.md.
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np
from numpy.typing import ArrayLike

from flightd.compiled import use_compiled
from flightd.control.position import target_yaw_rad
from flightd.planning.pso import KERNELS, DistanceCost, SwarmSettings, SwarmSolver, _pso_c

#: ``FLIGHTD_PURE_PLANNER=1`` makes ``step="auto"`` run the Python step around the PSO kernel
PURE_PLANNER_ENV = "FLIGHTD_PURE_PLANNER"
#: parameters beyond this magnitude run the Python step (the compiled one bounds its arithmetic)
_C_PARAM_BOUND = 1e6


@dataclass(frozen=True)
class PlannerParams:
    """Planner configuration. Units in the names; see the module docstring for the cost."""

    target_distance_m: float = 1.5  # d_iT (Fig. 13: 3 m between two drones)
    altitude_m: float = 1.5  # z_d, world ENU z of the reference
    circling_rate_rad_s: float = 0.3  # angular speed around the target; > 0 counter-clockwise (ENU)
    safety_distance_m: float = 1.0  # c
    rho: float = 1.0
    gamma: float = 0.2
    tie_break: float = 0.1  # λ: deviation from the paper (docs/paper.md#where-flightd-departs-from-the-paper)
    period_s: float = 0.05  # planning period (20 Hz)
    max_speed_m_s: float = 0.5  # box bound of h: |h_k| <= max_speed_m_s * period_s; <= cruise speed of eq. 5
    particles: int = 40
    iterations: int = 30
    inertia: float = 0.7
    cognitive: float = 1.5
    social: float = 1.5
    seed: int = 0
    collision_margin_m: float = 0.1  # hinge distance s = c + margin (keeps a buffer above c)
    collision_weight: float = 10.0  # κ: hinge slope per unit a_ij; must beat every other slope
    target_feedforward: bool = True  # use target_v_m_s (when given) to predict the next step
    spacing_mode: str = "slot"  # "slot" (default, see docs/planner.md) or "chord" (eq. 21 as printed)
    pso_kernel: str = "auto"  # "auto" (compiled when built), "c" or "numpy": same algorithm, see pso.py
    spacing_weight: float = 0.5  # weight of the slot attraction ("slot" mode); below rho
    reference_leash_m: float = 0.3  # plan from the last reference within this of the vehicle; 0 = eq. 25
    slot_gain: float = 0.03  # fraction of the measured slot error corrected per step ("slot" mode)
    collision_lookahead_s: float = 1.0  # hinge grows by this times the own speed towards a vehicle
    radial_trim_gain: float = 0.01  # per step; integral trim of the reference radius (0 = off)
    # Reference speed bound: "disc" keeps |h| <= h_max in every direction, so the reference never
    # outruns max_speed_m_s (the cruise speed of eq. 5); "box" is the PSO's square only, which
    # lets a diagonal reference move at sqrt(2) max_speed_m_s (see docs/planner.md).
    speed_bound: str = "disc"

    @property
    def h_max_m(self) -> float:
        """Half-width of the box of h [m]: the largest displacement per step in each axis."""
        return self.max_speed_m_s * self.period_s

    @property
    def omega_step_m(self) -> float:
        """ω_d of eq. 23 as a signed tangential displacement per planning step [m]."""
        return self.circling_rate_rad_s * self.target_distance_m * self.period_s

    def spacing_m(self, n: int) -> float:
        """Desired distance between ring neighbours for n vehicles: 2 d_iT sin(π/n) [m]."""
        return 2.0 * self.target_distance_m * math.sin(math.pi / n)


_FLOAT_FIELDS = {f.name for f in fields(PlannerParams) if f.type in ("float", float)}
_INT_FIELDS = ("particles", "iterations", "seed")


def planner_param_violations(p: PlannerParams) -> list[str]:
    """Every bad value of ``p``, one sentence each naming the field and the number (empty if fine)."""
    out: list[str] = []
    for name in sorted(_FLOAT_FIELDS):
        val = getattr(p, name)
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            out.append(f"{name} must be a finite number (got {val!r})")
    for name in _INT_FIELDS:
        val = getattr(p, name)
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
            out.append(f"{name} must be an integer (got {val!r})")
    if p.speed_bound not in ("disc", "box"):
        out.append(f"speed_bound must be 'disc' or 'box' (got {p.speed_bound!r})")
    if p.spacing_mode not in ("slot", "chord"):
        out.append(f"spacing_mode must be 'slot' or 'chord' (got {p.spacing_mode!r})")
    if p.pso_kernel not in ("auto", *KERNELS):
        choices = ", ".join(("auto", *KERNELS))
        out.append(f"pso_kernel must be one of {choices} in this install (got {p.pso_kernel!r})")
    if not isinstance(p.target_feedforward, bool):
        out.append(f"target_feedforward must be true or false (got {p.target_feedforward!r})")
    if out:
        return out
    positive = (
        "target_distance_m",
        "altitude_m",
        "safety_distance_m",
        "rho",
        "gamma",
        "period_s",
        "max_speed_m_s",
        "collision_weight",
    )
    for name in positive:
        if not getattr(p, name) > 0:
            out.append(f"{name} must be positive (got {getattr(p, name)})")
    for name in (
        "tie_break",
        "collision_margin_m",
        "cognitive",
        "social",
        "spacing_weight",
        "reference_leash_m",
        "collision_lookahead_s",
        "radial_trim_gain",
    ):
        if getattr(p, name) < 0:
            out.append(f"{name} must not be negative (got {getattr(p, name)})")
    if not 0 < p.slot_gain <= 1:
        out.append(f"slot_gain must be in (0, 1] (got {p.slot_gain})")
    if not 0 <= p.inertia < 1:
        out.append(f"inertia must be in [0, 1) for the swarm to converge (got {p.inertia})")
    if p.particles < 2:
        out.append(f"particles must be at least 2 (got {p.particles})")
    if p.iterations < 1:
        out.append(f"iterations must be at least 1 (got {p.iterations})")
    if p.seed < 0:
        out.append(f"seed must not be negative (got {p.seed})")
    if out:
        return out
    circ = abs(p.circling_rate_rad_s) * p.target_distance_m
    if not circ < p.max_speed_m_s:
        out.append(
            f"circling speed |circling_rate_rad_s| * target_distance_m = {circ:g} m/s must be below "
            f"max_speed_m_s = {p.max_speed_m_s:g} m/s (the step η would not fit the box of h)"
        )
    if not 2 * p.target_distance_m > p.safety_distance_m + p.collision_margin_m:
        out.append(
            f"two vehicles on opposite sides are 2*target_distance_m = {2 * p.target_distance_m:g} m "
            f"apart, not more than safety_distance_m + collision_margin_m = "
            f"{p.safety_distance_m + p.collision_margin_m:g} m"
        )
    return out


def collision_hinge_m(p: PlannerParams, closing_speed_m_s: float = 0.0) -> float:
    """Distance [m] at which the collision hinge against another vehicle starts.

    ``c + collision_margin_m + collision_lookahead_s * max(0, closing_speed_m_s)``, with
    ``closing_speed_m_s`` the own velocity's component towards that vehicle (m/s; 0 when
    hovering or without a measured velocity). Inside it the planner pushes the pair apart.
    """
    return p.safety_distance_m + p.collision_margin_m + p.collision_lookahead_s * max(0.0, closing_speed_m_s)


def circling_closing_speed_m_s(p: PlannerParams, n: int) -> float:
    """Own speed [m/s] towards the ring neighbour ahead while n vehicles circle a still target.

    The vehicle moves along the tangent at ``|circling_rate_rad_s| d_iT`` (at most
    ``max_speed_m_s``); the chord to the neighbour ahead makes the angle π/n with the tangent.
    """
    if n < 2:
        return 0.0
    speed = min(abs(p.circling_rate_rad_s) * p.target_distance_m, p.max_speed_m_s)
    return speed * math.cos(math.pi / n)


def max_formation_size(p: PlannerParams) -> int:
    """Largest n whose ring spacing 2 d_iT sin(π/n) exceeds the hinge distance c + margin
    (:func:`collision_hinge_m` of a vehicle that does not close in)."""
    guard = collision_hinge_m(p)
    n = 2
    while n < 10_000 and p.spacing_m(n + 1) > guard:
        n += 1
    return n if p.spacing_m(n) > guard else 1


@dataclass
class PlanOutput:
    """One planning step. ENU metres, m/s, rad."""

    p_d_m: np.ndarray  # (3,) reference position (eq. 25), z = altitude_m
    v_d_m_s: np.ndarray  # (3,) reference velocity h*/period_s, z = 0
    yaw_rad: float  # ENU yaw facing the target from p_d (atan2, eqs. 26-27 fixed)
    omega_step_m: float  # ω_i of eq. 23 this step: signed tangential displacement per step [m]
    cost: float  # Λ_i(h*) including tie-break and collision terms
    slot_angle_rad: float = 0.0  # own bearing from the target, ENU (atan2 of p_i - p_T)
    h_m: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) chosen displacement h*
    eta_m: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) η_i this step
    n_vehicles: int = 1  # formation size used (1 + live peers)
    ring_neighbours: tuple[int, ...] = ()  # ids of the previous and next vehicle in angular order
    spacing_m: float = 0.0  # desired ring-neighbour distance 2 d_iT sin(π/n) (0 when alone)
    #: the arrays' ten values as Python floats: p_d_m (3), v_d_m_s (3), h_m (2), eta_m (2)
    floats: list[float] | None = None


def _xy(value, what: str) -> complex:
    """Finite ENU (x, y[, z]) as complex x + 1j y; ValueError naming ``what`` otherwise."""
    if type(value) is np.ndarray:
        # Python floats: indexing an array element by element costs more than converting it
        value = value.tolist() if value.ndim == 1 else value.reshape(-1).tolist()
    if type(value) is tuple or type(value) is list:
        # the usual input, three plain floats, in fewer steps: x - x is 0.0 exactly for a finite
        # x and NaN for a NaN or an infinity, so the sum is 0.0 only when all three are finite
        if len(value) == 3:
            x, y, z = value
            if (
                type(x) is float
                and type(y) is float
                and type(z) is float
                and (x - x) + (y - y) + (z - z) == 0.0
            ):
                return complex(x, y)
    try:
        n = len(value)
    except TypeError as exc:
        raise ValueError(f"{what} is not a numeric position: {value!r}") from exc
    if n not in (2, 3):
        raise ValueError(f"{what} must have 2 or 3 components (x, y[, z]), got {n}")
    try:
        x, y = float(value[0]), float(value[1])
        z = float(value[2]) if n == 3 else 0.0
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not a numeric position: {value!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{what} is not finite: {[x, y, z][:n]}")
    return complex(x, y)


def _many_xy(values) -> list[complex] | None:
    """:func:`_xy` of many positions at once (one NumPy conversion), bit for bit the same; None
    when any of them is not a finite 2- or 3-vector (the caller then names the bad one)."""
    try:
        a = np.array(list(values), dtype=float)
    except (TypeError, ValueError):
        return None
    if a.ndim != 2 or a.shape[1] not in (2, 3) or not np.isfinite(a).all():
        return None
    return np.ascontiguousarray(a[:, :2]).view(np.complex128).ravel().tolist()


class SurroundPlanner:
    """Eqs. 21–25 for vehicle ``vehicle_id``. Keeps a warm start and a seeded RNG between calls.

    ``step``: ``"auto"`` (the compiled step, ``_pso_c.plan_step``, where it is built, the PSO
    kernel is the compiled one and ``FLIGHTD_PURE_PLANNER`` is not ``"1"``), ``"c"`` (ValueError
    where it cannot run) or ``"python"``. Both give the same results to the bit; the compiled
    one hands any input it does not take (another type, a non-finite or huge value) to the
    Python before it changes anything.
    """

    def __init__(self, params: PlannerParams, vehicle_id: int, step: str = "auto"):
        bad = planner_param_violations(params)
        if bad:
            raise ValueError("planner parameters: " + "; ".join(bad))
        if isinstance(vehicle_id, bool) or not isinstance(vehicle_id, (int, np.integer)):
            raise ValueError(f"vehicle_id must be an integer (got {vehicle_id!r})")
        self.params = params
        self.vehicle_id = int(vehicle_id)
        self._settings = SwarmSettings(
            params.particles, params.iterations, params.inertia, params.cognitive, params.social
        )
        # per-step constants of the cost (params is frozen)
        self._h_max = params.h_max_m
        self._hinge0 = collision_hinge_m(params)
        self._reach0 = self._hinge0 + math.sqrt(2.0) * self._h_max + 1e-9
        floats = (
            params.target_distance_m,
            params.safety_distance_m,
            params.gamma,
            params.rho,
            params.tie_break,
            params.period_s,
            self._h_max,
            params.omega_step_m,
            params.collision_weight,
            params.spacing_weight,
            params.reference_leash_m,
            params.slot_gain,
            params.collision_lookahead_s,
            params.radial_trim_gain,
            self._hinge0,
            self._reach0,
            params.altitude_m,
            params.inertia,
            params.cognitive,
            params.social,
        )
        floats = tuple(float(x) for x in floats)
        runnable = (
            _pso_c is not None
            and params.pso_kernel in ("auto", "c")
            and all(abs(x) <= _C_PARAM_BOUND for x in floats)
        )
        if step == "c" and _pso_c is not None and not runnable:
            raise ValueError(
                "the compiled planner step needs the compiled PSO kernel and parameters below 1e6"
            )
        #: which implementation runs the step around the PSO kernel: "c" or "python"
        compiled = use_compiled(
            step, _pso_c is not None, name="step", what="planner step", pure_env=PURE_PLANNER_ENV
        )
        self.step = "c" if compiled and runnable else "python"
        self._c_params = (
            _pso_c.params(
                floats,
                self.vehicle_id,
                params.particles,
                params.iterations,
                params.target_feedforward,
                params.spacing_mode == "chord",
                params.speed_bound == "disc",
            )
            if self.step == "c"
            else None
        )
        self.reset()

    def reset(self) -> None:
        """Forget the warm start, the reference and the last yaw; restart the RNG from the seed."""
        self._rng = np.random.default_rng([self.params.seed, self.vehicle_id])
        self._solver = SwarmSolver(self._settings, self._rng, kernel=self.params.pso_kernel)
        self._raw = self._rng.bit_generator.random_raw  # the compiled step draws its key itself
        self._last_h: complex | None = None
        self._ref: complex | None = None
        self._last_yaw = 0.0
        self._radial_trim = 0.0

    def build_cost(
        self,
        own_p_m: ArrayLike,
        target_p_m: ArrayLike,
        peers: Mapping[int, ArrayLike],
        obstacles_xy: Sequence[ArrayLike] = (),
        target_v_m_s: ArrayLike | None = None,
        base_p_m: ArrayLike | None = None,
        own_v_m_s: ArrayLike | None = None,
    ) -> tuple[DistanceCost, dict]:
        """The cost Λ_i of this step as a :class:`DistanceCost` over h, and its ingredients.

        ``base_p_m``: the point the displacement h starts from (default: own position; see
        ``reference_leash_m``). Ring order and ω_i use the measured positions, the cost geometry
        uses the base. ``own_v_m_s``: the vehicle's measured velocity (ENU m/s, optional) for the
        collision lookahead. Validates every input (ValueError naming the
        bad one). The dict holds
        ``eta`` (complex), ``omega_step_m``, ``slot_angle_rad``, ``ring`` (neighbour ids),
        ``spacing_m``, ``n``, ``target`` (complex, after feed-forward), ``ff`` (complex target
        step), ``own`` and ``base`` (complex).
        """
        pi = _xy(own_p_m, "own position")
        pb = pi if base_p_m is None else _xy(base_p_m, "base position")
        pt, peer_xy, obs, own_v, ff = self._inputs(target_p_m, peers, obstacles_xy, target_v_m_s, own_v_m_s)
        return self._cost(pi, pb, pt, peer_xy, obs, own_v, ff, self._radial_trim)

    def _inputs(self, target_p_m, peers, obstacles_xy, target_v_m_s, own_v_m_s):
        """Validated inputs other than the own position: target, peers, obstacles, own velocity
        (complex ENU; None when not given) and the target's feed-forward step (complex)."""
        pt = _xy(target_p_m, "target position")
        if not isinstance(peers, Mapping):
            raise ValueError(f"peers must map vehicle id to position (got {type(peers).__name__})")
        peer_xy: dict[int, complex] = {}
        own_id = self.vehicle_id
        for pid in peers:
            if type(pid) is not int and (isinstance(pid, bool) or not isinstance(pid, (int, np.integer))):
                raise ValueError(f"peer id {pid!r} is not an integer")
            if int(pid) == own_id:
                raise ValueError(f"peer id {pid} is this vehicle's own id")
        xy = _many_xy(peers.values()) if len(peers) >= 6 else None
        if xy is not None:
            peer_xy = {int(pid): z for pid, z in zip(peers, xy, strict=True)}
        else:
            for pid, pos in peers.items():
                peer_xy[int(pid)] = _xy(pos, f"position of peer {pid}")
        obs = [_xy(o, f"obstacle {k}") for k, o in enumerate(obstacles_xy)] if obstacles_xy else []
        own_v = None if own_v_m_s is None else _xy(own_v_m_s, "own velocity")
        ff = 0j
        if target_v_m_s is not None:
            vt = _xy(target_v_m_s, "target velocity")
            if self.params.target_feedforward:
                ff = vt * self.params.period_s
        return pt, peer_xy, obs, own_v, ff

    def _cost(
        self,
        pi: complex,
        pb: complex,
        pt: complex,
        peer_xy: dict[int, complex],
        obs: list[complex],
        own_v: complex | None,
        ff: complex,
        trim: float,
    ) -> tuple[DistanceCost, dict]:
        """:meth:`build_cost` on validated inputs (complex ENU xy, see :meth:`_inputs`) and the
        radial trim ``trim`` [m]."""
        prm = self.params
        n = 1 + len(peer_xy)
        r = prm.target_distance_m
        c, gamma = prm.safety_distance_m, prm.gamma
        rel = pi - pt
        d_it_now = abs(rel)
        slot_angle = math.atan2(rel.imag, rel.real)

        # ring neighbours from the angular order around the target; ids break ties, so every
        # vehicle that sees the same positions derives the same order
        ring: tuple[int, ...] = ()
        spacing = 0.0
        if n >= 2:
            bearing = {pid: cmath.phase(q - pt) for pid, q in peer_xy.items()}  # atan2(y, x)
            order = sorted([(slot_angle, self.vehicle_id)] + [(b, pid) for pid, b in bearing.items()])
            ids = [pid for _, pid in order]
            k = ids.index(self.vehicle_id)
            prev_id, next_id = ids[k - 1], ids[(k + 1) % n]
            ring = (prev_id,) if prev_id == next_id else (prev_id, next_id)
            spacing = prm.spacing_m(n)

        rel_b = pb - pt
        d_b = abs(rel_b)
        r_ref = r - trim  # radius of the reference circle (see plan())
        two_pi = 2.0 * math.pi
        slot_err = 0.0
        gap_prev = gap_next = 0.0
        if ring:
            # measured angular gaps to the ring neighbours (through this vehicle's side)
            gap_prev = (slot_angle - bearing[ring[0]]) % two_pi
            gap_next = (bearing[ring[-1]] - slot_angle) % two_pi
            if n == 2:
                gap_next = two_pi - gap_prev
            # error to the midpoint between the neighbours (n = 2: to the point opposite the peer)
            slot_err = 0.5 * (gap_next - gap_prev)
        if prm.spacing_mode == "chord":
            # eq. 23 as printed, on measured distances
            err = abs(d_it_now - r)
            for pid in ring:
                err += abs(abs(peer_xy[pid] - pi) - spacing)
        else:
            # eq. 23 with the formation error taken where the cost acts: the reference's distance
            # to the target and the measured angular gaps (as arc lengths); a uniform tracking
            # lag of all vehicles then does not slow the circling (docs/planner.md)
            err = abs(d_b - r_ref)
            if ring:
                gap_d = two_pi / n
                err += r * (abs(gap_prev - gap_d) + abs(gap_next - gap_d))
        # the angular rate is ω_d on the (trimmed) reference circle
        omega_i = prm.omega_step_m * (r_ref / r) * math.exp(-err)
        if ff:
            # Circling yields to following a moving target: the step η is capped so that target
            # motion plus circling (plus a margin of half the target step for corrections) fits
            # the box; without this the vehicle whose circling adds to the target's motion
            # falls behind and the spacing oscillates (docs/planner.md).
            cap = max(0.0, self._h_max - 1.5 * abs(ff))
            omega_i = math.copysign(min(abs(omega_i), cap), omega_i)
        tangent = 1j * rel_b / d_b if d_b > 1e-6 else 0j  # counter-clockwise unit tangent at the base
        eta = omega_i * tangent

        # Rows: residual rows first (target, chord spacing in "chord" mode, hinges), then plain
        # distance rows (slot attraction in "slot" mode, tie-break).
        centres: list[complex] = []
        d_list: list[float] = []
        wb: list[float] = []
        wa_b: list[float] = []  # plain-distance weights of the residual rows (hinges only)
        const = 0.0
        shift = eta - pb  # x = p_b - η + h, so ‖q - x‖ = ‖(q - p_b + η) - h‖
        pt_next = pt + ff
        centres.append(pt_next + shift)
        d_list.append(r_ref)
        wb.append(prm.rho)
        wa_b.append(0.0)
        slot = None
        if ring and prm.spacing_mode == "chord":
            for pid in ring:
                q = peer_xy[pid]
                centres.append(q + ff + shift)
                d_list.append(spacing)
                wb.append(1.0 + math.exp((c - abs(q - pi)) / gamma))
                wa_b.append(0.0)
        elif ring:
            # Slot: on the target circle at the base's bearing, turned by a fraction slot_gain of
            # the measured angular error to the midpoint between the ring neighbours. The error
            # is measured vehicle-to-vehicle (all lag their references alike) and applied to the
            # reference, see docs/planner.md.
            th_base = math.atan2(rel_b.imag, rel_b.real) if d_b > 1e-6 else slot_angle
            th_slot = th_base + prm.slot_gain * slot_err
            slot = pt_next + r_ref * complex(math.cos(th_slot), math.sin(th_slot))
        # Hinge on the reference p_i + h against every other vehicle and obstacle that the box
        # can bring within reach: hinge(s - δ) = (|δ - s| - (δ - s)) / 2. With the own velocity
        # known, the hinge distance grows by collision_lookahead_s times the speed towards that
        # vehicle, so that a vehicle flying at another starts to part before its momentum
        # carries it inside c (docs/planner.md); the vehicle's measured momentum sets it.
        hinge0, look, reach0 = self._hinge0, prm.collision_lookahead_s, self._reach0
        box_reach = math.sqrt(2.0) * self._h_max
        # no closing speed exceeds |own_v|: a vehicle beyond that reach is out of reach for sure
        far = reach0 + look * abs(own_v) + 1e-6 if own_v is not None else reach0
        for q in (*peer_xy.values(), *obs):
            if abs(q - pb) > far:
                continue
            towards = 0.0
            if own_v is not None:
                to_q = q - pi
                dq = abs(to_q)
                if dq > 1e-9:
                    towards = (own_v.real * to_q.real + own_v.imag * to_q.imag) / dq
            if towards > 0.0:
                guard = hinge0 + look * towards  # collision_hinge_m(prm, towards)
                reach = guard + box_reach + 1e-9
            else:
                guard, reach = hinge0, reach0
            if abs(q - pb) - reach > 0:
                continue
            d_now = min(abs(q - pi), abs(q - pb))
            kappa = prm.collision_weight * (1.0 + math.exp((c - d_now) / gamma))
            centres.append(q - pb)
            d_list.append(guard)
            wb.append(0.5 * kappa)
            wa_b.append(-0.5 * kappa)
            const += 0.5 * kappa * guard
        if prm.speed_bound == "disc":
            # max(0, ‖h‖ - h_max) with a slope above every other term's: the PSO searches the disc
            # inside its square box (plan() also projects the result onto it).
            k_disc = 1e3
            centres.append(0j)
            d_list.append(self._h_max)
            wb.append(0.5 * k_disc)
            wa_b.append(0.5 * k_disc)
            const -= 0.5 * k_disc * self._h_max
        wa = list(wa_b)
        if slot is not None:
            centres.append(slot + shift)
            wa.append(prm.spacing_weight)
        centres.append(eta)  # tie-break λ‖h - η‖
        wa.append(prm.tie_break)
        cost = DistanceCost.from_rows(centres, d_list, wb, wa, const)
        info = {
            "eta": eta,
            "omega_step_m": omega_i,
            "slot_angle_rad": slot_angle,
            "ring": ring,
            "spacing_m": spacing,
            "n": n,
            "target": pt_next,
            "ff": ff,
            "own": pi,
            "base": pb,
        }
        return cost, info

    def _begin(self, own_p_m, target_p_m, peers, obstacles_xy, target_v_m_s, own_v_m_s):
        """The step's part before the PSO, changing nothing: ``(trim, cost, info)``, the radial
        trim of this step, the cost rows and :meth:`build_cost`'s dict (what ``_pso_c.plan_step``
        computes with ``rows_only``). Validates every input (ValueError naming the bad one)."""
        prm = self.params
        own = _xy(own_p_m, "own position")
        tgt, peer_xy, obs, own_v, ff = self._inputs(target_p_m, peers, obstacles_xy, target_v_m_s, own_v_m_s)
        trim = self._radial_trim
        if prm.reference_leash_m > 0 and prm.radial_trim_gain > 0:
            # Integral trim of the reference radius on the measured distance error near the
            # circle: eq. 5 lags a circular reference outwards (no acceleration feed-forward;
            # docs/planner.md#radial-trim), the trim moves the reference in by as much.
            e = abs(own - tgt) - prm.target_distance_m
            if abs(e) < 0.2:
                trim = min(0.2, max(-0.2, trim + prm.radial_trim_gain * e))
        base = own
        if prm.reference_leash_m > 0 and self._ref is not None:
            # plan from the last reference (a trajectory), kept on a leash to the vehicle
            d = self._ref - own
            dist = abs(d)
            base = self._ref if dist <= prm.reference_leash_m else own + d * (prm.reference_leash_m / dist)
        cost, info = self._cost(own, base, tgt, peer_xy, obs, own_v, ff, trim)
        return trim, cost, info

    def plan(
        self,
        own_p_m: ArrayLike,
        target_p_m: ArrayLike,
        peers: Mapping[int, ArrayLike],
        obstacles_xy: Sequence[ArrayLike] = (),
        target_v_m_s: ArrayLike | None = None,
        own_v_m_s: ArrayLike | None = None,
    ) -> PlanOutput:
        """One planning step (eq. 25). Positions ENU metres (xy or xyz), ``target_v_m_s`` ENU m/s.

        ``own_v_m_s`` (optional, ENU m/s): the vehicle's measured velocity; when given, the
        collision hinge looks ahead along it (recommended on a real vehicle).

        Raises ValueError on any non-finite or malformed input (nothing is planned then).
        """
        if self._c_params is not None:
            r = _pso_c.plan_step(
                self._c_params,
                own_p_m,
                target_p_m,
                peers,
                obstacles_xy,
                target_v_m_s,
                own_v_m_s,
                self._last_h,
                self._ref,
                self._last_yaw,
                self._radial_trim,
                self._raw,
                False,
            )
            if r is not None:
                h, value, pd, yaw, trim, out, omega_i, slot_angle, n, ring, spacing = r
                self._radial_trim, self._last_h, self._ref, self._last_yaw = trim, h, pd, yaw
                a = np.array(out)
                return PlanOutput(
                    a[0:3], a[3:6], yaw, omega_i, value, slot_angle, a[6:8], a[8:10], n, ring, spacing, out
                )
        prm = self.params
        trim, cost, info = self._begin(own_p_m, target_p_m, peers, obstacles_xy, target_v_m_s, own_v_m_s)
        self._radial_trim = trim
        eta, ff = info["eta"], info["ff"]
        seeds = [eta + ff, 0j]
        if self._last_h is not None:
            seeds.insert(0, self._last_h)
        h_max = self._h_max
        h, value = self._solver.minimize(cost, h_max, seeds)
        if prm.speed_bound == "disc" and abs(h) > h_max:
            h *= h_max / abs(h)
            value = cost.value_at(h)
        self._last_h = h
        pd = info["base"] + h
        self._ref = pd
        yaw = target_yaw_rad((pd.real, pd.imag), (info["target"].real, info["target"].imag), self._last_yaw)
        self._last_yaw = yaw
        period = prm.period_s
        floats = [
            pd.real,
            pd.imag,
            float(prm.altitude_m),
            h.real / period,
            h.imag / period,
            0.0,
            h.real,
            h.imag,
            eta.real,
            eta.imag,
        ]
        out = np.array(floats)  # one array, four disjoint views (one NumPy conversion instead of four)
        return PlanOutput(
            p_d_m=out[0:3],
            v_d_m_s=out[3:6],
            yaw_rad=yaw,
            omega_step_m=float(info["omega_step_m"]),
            cost=float(value),
            slot_angle_rad=float(info["slot_angle_rad"]),
            h_m=out[6:8],
            eta_m=out[8:10],
            n_vehicles=int(info["n"]),
            ring_neighbours=tuple(info["ring"]),
            spacing_m=float(info["spacing_m"]),
            floats=floats,
        )
