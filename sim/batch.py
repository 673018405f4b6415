"""Vectorised (across vehicles) versions of the 1 kHz inner loop: eq. (1) RK4 and eq. (16).

``sim.dynamics.step`` and ``flightd.control.attitude.AttitudeController`` stay the reference;
these classes compute the same thing for n vehicles at once (tests check agreement to 1e-9) so
that the lockstep simulator does not call per-vehicle Python functions a thousand times a
second. State rows are ``[p_m (3), v_m_s (3), q (4), omega_rad_s (3)]`` (ENU, FLU→ENU, FLU).
Pure, on the caller's thread: the lockstep simulators', or the simulator's loop thread for a
batched fleet.

Speed trick of :class:`BatchDynamics`: every derivative of eq. (1) is a quadratic form in the
extended vector ``z = [v, q, Ω, √(T/m) q, 1, c, τ/J]`` (c = constant acceleration: thrust-axis
constant, gravity, external force / m), so one gather of the 30 needed pairs, one multiply and
one small matrix product per RK4 stage give the whole derivative for all vehicles.
"""

from __future__ import annotations

import numpy as np

from flightd.control.attitude import AttitudeGains
from flightd.numeric import ufunc_clip
from sim.airframe import Airframe
from sim.dynamics import RigidBodyState, rk4_inplace

try:  # the optional compiled inner step (setup.py); ScalarInnerLoop is the reference
    from sim import _inner_c
except ImportError:  # pragma: no cover - depends on the install having had a C compiler
    _inner_c = None
if _inner_c is not None and getattr(_inner_c, "API", None) != 3:  # pragma: no cover - stale build
    _inner_c = None
#: whether :class:`CompiledInnerLoop` is available in this install
COMPILED_INNER = _inner_c is not None

_clip = ufunc_clip()


# extended-state column layout (13 state columns, then the per-step constants)
_P, _V, _Q, _W, _SQ, _ONE, _C, _TJ = 0, 3, 6, 10, 13, 17, 18, 21
_WIDTH = 24
_Z0 = _V  # the quadratic form uses columns 3..23
_NZ = _WIDTH - _Z0


def pack_states(states) -> np.ndarray:
    """(13, n) array (one column per vehicle) from a sequence of :class:`RigidBodyState`."""
    return np.array([s.as_vector() for s in states], dtype=float).reshape(-1, 13).T.copy()


def unpack_state(x: np.ndarray, i: int) -> RigidBodyState:
    """Column ``i`` of a (13, n) state array as a :class:`RigidBodyState`."""
    return RigidBodyState.from_vector(np.asarray(x[:13, i], dtype=float))


def _pair_map(af: Airframe) -> tuple[np.ndarray, np.ndarray]:
    """The products eq. (1) needs: ``derivative = M @ (z[ia] * z[ib])``.

    Returns ``(idx (2, k) rows of z to multiply, M (13, k))`` for the layout above.
    """
    pairs: dict[tuple[int, int], int] = {}
    cols: list[tuple[int, int, float]] = []

    def put(i, j, out, coef):
        key = (min(i, j) - _Z0, max(i, j) - _Z0)
        if key not in pairs:
            pairs[key] = len(pairs)
        cols.append((out, pairs[key], coef))

    one = _ONE
    for k in range(3):  # p' = v
        put(_V + k, one, _P + k, 1.0)
    w, x, y, z = (_SQ + k for k in range(4))  # √(T/m) q: products give (T/m) q q
    put(w, y, _V + 0, 2.0)
    put(x, z, _V + 0, 2.0)
    put(y, z, _V + 1, 2.0)
    put(w, x, _V + 1, -2.0)
    put(x, x, _V + 2, -2.0)
    put(y, y, _V + 2, -2.0)
    for k in range(3):  # constant acceleration (1 · c)
        put(one, _C + k, _V + k, 1.0)
    qw, qx, qy, qz = (_Q + k for k in range(4))
    ox, oy, oz = (_W + k for k in range(3))
    # q' = 1/2 q ⊗ [0, Ω]
    for i, j, out, c in (
        (qx, ox, 0, -0.5),
        (qy, oy, 0, -0.5),
        (qz, oz, 0, -0.5),
        (qw, ox, 1, 0.5),
        (qy, oz, 1, 0.5),
        (qz, oy, 1, -0.5),
        (qw, oy, 2, 0.5),
        (qx, oz, 2, -0.5),
        (qz, ox, 2, 0.5),
        (qw, oz, 3, 0.5),
        (qx, oy, 3, 0.5),
        (qy, ox, 3, -0.5),
    ):
        put(i, j, _Q + out, c)
    jx, jy, jz = (float(v) for v in af.inertia_kg_m2)
    # Ω' = τ/J - (Ω × JΩ)/J
    put(oy, oz, _W + 0, -(jz - jy) / jx)
    put(ox, oz, _W + 1, -(jx - jz) / jy)
    put(ox, oy, _W + 2, -(jy - jx) / jz)
    for k in range(3):
        put(one, _TJ + k, _W + k, 1.0)
    idx = np.array(sorted(pairs, key=pairs.get)).T.copy()
    m = np.zeros((13, len(pairs)))
    for out, col, coef in cols:
        m[out, col] += coef
    return idx, m


class BatchDynamics:
    """Eq. (1) with RK4 for ``n`` identical airframes, in place on a (13, n) state array.

    Same saturation and ground contact as :func:`sim.dynamics.step`; adds an optional external
    ENU force per vehicle (gusts), which the reference does not have. Component-major layout
    (rows = state components, columns = vehicles) keeps every slice contiguous.
    """

    def __init__(self, af: Airframe, n: int, ground_z_m: float = 0.0):
        self.af = af
        self.n = int(n)
        self.ground_z_m = float(ground_z_m)
        self._idx, self._m = _pair_map(af)
        npair = self._idx.shape[1]
        # gather as a 0/1 matrix product: one BLAS call is cheaper than np.take here
        self._sel = np.zeros((2 * npair, _NZ))
        self._sel[np.arange(2 * npair), self._idx.reshape(-1)] = 1.0
        self._ext = np.zeros((4, _WIDTH, n))  # x and the three RK4 stage points, extended
        self._ext[:, _ONE] = 1.0
        self._z = [e[_Z0:] for e in self._ext]
        self._qv = [e[_Q : _Q + 4] for e in self._ext]
        self._sqv = [e[_SQ : _SQ + 4] for e in self._ext]
        self._xv = [e[:13] for e in self._ext]
        self.x = self._xv[0]  # (13, n) state; pass it to step() to skip a copy in and out
        self._gather = np.empty((2, npair, n))
        self._gather2 = self._gather.reshape(2 * npair, n)
        self._prod = np.empty((npair, n))
        self._k = np.zeros((4, 13, n))
        self._k2 = self._k.reshape(4, 13 * n)
        self._inc = np.empty(13 * n)
        self._inc2 = self._inc.reshape(13, n)
        self._q2 = np.empty((4, n))
        self._qn = np.empty(n)
        self._ones4 = np.ones(4)
        self._tmax = np.full(n, af.max_thrust_n)
        self._tmin = np.zeros(n)
        self._taumax = np.repeat(np.asarray(af.max_torque_nm, dtype=float)[:, None], n, axis=1)
        self._taumin = -self._taumax
        self._thrust = np.empty(n)
        self._tau = np.empty((3, n))
        self._sqrt_tm = np.empty(n)
        self._inv_j = (1.0 / af.inertia_kg_m2)[:, None]
        self._inv_m = np.array(1.0 / af.mass_kg)
        self._g = np.array([[0.0], [0.0], [-af.gravity_m_s2]])
        self._dt = None
        self._ext_set = False
        self._z_before = np.empty(n)

    def _set_dt(self, dt_s: float) -> None:
        self._dt = dt_s
        self._half = np.array(0.5 * dt_s)
        self._full = np.array(dt_s)
        # stage derivatives come out pre-scaled (h/2 k1, h/2 k2, h k3, k4), so the stage points
        # are one add each; the RK4 weights dt/6 (1, 2, 2, 1) are rescaled to match
        self._ms = (0.5 * dt_s * self._m, 0.5 * dt_s * self._m, dt_s * self._m, self._m)
        self._wrk = np.array([1.0 / 3.0, 2.0 / 3.0, 1.0 / 3.0, dt_s / 6.0])

    def step(
        self,
        x: np.ndarray,
        thrust_n,
        torque_nm,
        dt_s: float,
        external_force_n=None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance ``x`` (13, n) in place by ``dt_s``. thrust_n (n,) [N]; torque_nm (3, n) [N m],
        body FLU; external_force_n (3, n) [N] ENU or None.

        Returns ``(on_ground (n,) bool, touchdown (n,) bool, touchdown_speed_m_s (n,))``.
        """
        if dt_s != self._dt:
            self._set_dt(dt_s)
        thrust, tau = self._thrust, self._tau
        _clip(thrust_n, self._tmin, self._tmax, thrust)
        _clip(torque_nm, self._taumin, self._taumax, tau)
        ext = self._ext
        e0 = ext[0]
        sq = self._sqrt_tm
        np.multiply(thrust, self._inv_m, sq)
        c = e0[_C : _C + 3]
        if external_force_n is not None:
            np.multiply(external_force_n, self._inv_m, c)
            c[2] += sq
            c[2] += self._g[2]
            self._ext_set = True
        else:
            if self._ext_set:
                c[:2] = 0.0
                self._ext_set = False
            np.add(sq, self._g[2], c[2])
        np.sqrt(sq, sq)
        np.multiply(tau, self._inv_j, e0[_TJ : _TJ + 3])
        ext[1:, _C:] = e0[_C:]
        own = x is self.x
        if not own:
            e0[:13] = x
            x_in = x
            x = self.x
        ground = self.ground_z_m
        np.copyto(self._z_before, x[2])
        k, sel, gather, gather2, prod, ms = (
            self._k,
            self._sel,
            self._gather,
            self._gather2,
            self._prod,
            self._ms,
        )
        mul, dot, add = np.multiply, np.dot, np.add
        for i in range(4):
            mul(self._qv[i], sq, self._sqv[i])
            dot(sel, self._z[i], gather2)
            mul(gather[0], gather[1], prod)
            dot(ms[i], prod, k[i])
            if i < 3:
                add(x, k[i], self._xv[i + 1])
        np.dot(self._wrk, self._k2, self._inc)
        x += self._inc2
        q = x[6:10]
        mul(q, q, self._q2)
        np.dot(self._ones4, self._q2, self._qn)
        np.sqrt(self._qn, self._qn)
        q /= self._qn
        if x[2].min() > ground:
            if not own:
                x_in[...] = x
            return np.zeros(self.n, dtype=bool), np.zeros(self.n, dtype=bool), np.zeros(self.n)
        on_ground = x[2] <= ground
        before = self._z_before <= ground + 1e-9
        touchdown = on_ground & ~before
        speed = np.where(touchdown, np.maximum(0.0, -x[5]), 0.0)
        x[2, on_ground] = ground
        x[3:6, on_ground] = 0.0
        x[10:13, on_ground] = 0.0
        if not own:
            x_in[...] = x
        return on_ground, touchdown, speed


def _quat_product_map() -> np.ndarray:
    """M (4, 16): (a ⊗ b)[i] = Σ_{j,k} M[i, 4 j + k] a[j] b[k] (Hamilton product)."""
    m = np.zeros((4, 4, 4))
    sign = {
        0: ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),
        1: ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
        2: ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),
        3: ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)),
    }
    for i, terms in sign.items():
        for j, k, c in terms:
            m[i, j, k] = c
    return m.reshape(4, 16)


class BatchAttitudeController:
    """Eq. (16) for n vehicles: same math as :class:`flightd.control.attitude.AttitudeController`.

    Component-major arrays: q (4, n), Ω (3, n), τ (3, n). Call :meth:`set_reference` when q_d
    changes (100 Hz) and :meth:`torque` every step (1 kHz).
    """

    def __init__(self, gains: AttitudeGains, inertia_kg_m2, n: int):
        from flightd.control.attitude import AttitudeController

        AttitudeController(gains, inertia_kg_m2)  # validates gains and inertia (raises on bad ones)
        g = gains
        self.n = int(n)
        self.j = np.asarray(inertia_kg_m2, dtype=float).reshape(3)

        def col(v):
            return np.asarray(v, dtype=float).reshape(3, 1)

        self._krkc2 = col(2.0 * g.k_r * g.k_c)  # the 2 of ϑ_e = 2 ln(q_e) folded in
        self._kc = col(g.k_c)
        self._kd = col(g.k_d)
        self._jkr = col(self.j * g.k_r)
        self._d = (g.d_xy, g.d_z)
        self._c = (g.c_xy, g.c_z)
        self._qmap = _quat_product_map()
        self._qdc = np.zeros((4, 1, n))  # conjugate of q_d, shaped for the outer product
        self._qdc[0] = 1.0
        self._prod = np.empty((4, 4, n))
        self._prod2 = self._prod.reshape(16, n)
        self._qe = np.empty((4, n))
        self._neg = np.empty(n, dtype=bool)
        self._w = np.empty(n)
        self._s = np.empty(n)
        jx, jy, jz = self.j
        gm = np.zeros((3, 3, 3))  # Ω × JΩ as a quadratic form in Ω
        gm[0, 1, 2], gm[1, 2, 0], gm[2, 0, 1] = jz - jy, jx - jz, jy - jx
        self._gm = gm.reshape(3, 9)
        self._ww = np.empty((3, 3, n))
        self._ww2 = self._ww.reshape(9, n)
        self._arg = np.empty((3, n))
        self._outer = np.empty((3, n))
        self._tau = np.empty((3, n))

    def set_reference(self, q_d: np.ndarray) -> None:
        """q_d (4, n) desired attitudes (FLU→ENU)."""
        a = np.asarray(q_d, dtype=float).reshape(4, self.n)
        self._qdc[0, 0] = a[0]
        np.negative(a[1:], out=self._qdc[1:, 0])

    @staticmethod
    def _sigma(a: np.ndarray, b_xy: float, b_z: float) -> None:
        """σ_cyl (eqs. 2-4) per column of a (3, n), in place."""
        nxy = np.hypot(a[0], a[1])
        if nxy.max() > b_xy:
            big = nxy > b_xy
            s = np.ones_like(nxy)
            np.divide(b_xy, nxy, out=s, where=big)
            a[:2] *= s
        _clip(a[2], -b_z, b_z, a[2])

    def _half_log(self, q: np.ndarray) -> np.ndarray:
        """ln(q_e) (3, n) with q_e = q_d* ⊗ q taken with a non-negative scalar part."""
        np.multiply(self._qdc, q[None, :, :], self._prod)
        qe = self._qe
        np.dot(self._qmap, self._prod2, qe)
        np.less(qe[0], 0.0, self._neg)
        np.negative(qe, out=qe, where=self._neg)
        w = _clip(qe[0], -1.0, 1.0, self._w)
        v = qe[1:4]
        s = np.hypot(v[0], v[1], self._s)
        np.hypot(s, v[2], s)
        # near the identity atan2(s, w)/s -> 1/w, the reference's v/w: a floor on s keeps the
        # same value without a branch (w ~ 1 there once q_e has w >= 0)
        np.maximum(s, 1e-300, out=s)
        ratio = np.arctan2(s, w)
        ratio /= s
        return v * ratio

    def attitude_error(self, q: np.ndarray) -> np.ndarray:
        """ϑ_e = 2 ln(q_d* ⊗ q) [rad], (3, n), short way round."""
        return 2.0 * self._half_log(q)

    def torque(self, q: np.ndarray, omega_rad_s: np.ndarray) -> np.ndarray:
        """τ [N m] body FLU, (3, n), for attitudes q (4, n) and body rates Ω (3, n).

        Returns an internal buffer, valid until the next call.
        """
        w = omega_rad_s
        arg = self._half_log(q)
        arg *= self._krkc2
        arg += w
        self._sigma(arg, *self._d)
        arg *= self._kd
        outer = self._outer
        np.multiply(self._kc, w, outer)
        outer += arg
        self._sigma(outer, *self._c)
        np.multiply(w[:, None, :], w[None, :, :], self._ww)
        tau = np.dot(self._gm, self._ww2, self._tau)
        outer *= self._jkr
        tau -= outer
        return tau


class ScalarInnerLoop:
    """The same 1 kHz inner step (eq. 16 then eq. 1 RK4) in plain Python floats, per vehicle.

    For a handful of vehicles NumPy's per-call overhead (about 60 calls per step for the
    vectorised path) costs more than the arithmetic, and scalar ``math`` code is faster; from
    about five vehicles up the vectorised classes win (timings: benchmarks/RESULTS.md). Same
    layout as the batch classes: state (13, n), q_d (4, n).
    """

    def __init__(self, gains: AttitudeGains, af: Airframe, n: int, ground_z_m: float = 0.0):
        from flightd.control.attitude import AttitudeController

        self._ctrl = AttitudeController(gains, af.inertia_kg_m2)  # validates gains and inertia
        self.n = int(n)
        self.af = af
        self.ground_z_m = float(ground_z_m)
        self._qd = [(1.0, 0.0, 0.0, 0.0)] * self.n

    def set_reference(self, q_d: np.ndarray) -> None:
        """q_d (4, n) desired attitudes (FLU→ENU)."""
        a = np.asarray(q_d, dtype=float).reshape(4, self.n)
        self._qd = [tuple(float(v) for v in a[:, i]) for i in range(self.n)]

    def torque(self, i: int, q, w) -> tuple[float, float, float]:
        """Eq. (16) for vehicle ``i``: q (4 floats), Ω (3 floats) → τ [N m] body FLU."""
        return self._ctrl.torque_floats(q, w, self._qd[i])

    def rk4(
        self, s: list, thrust_n: float, tau, dt_s: float, ext=(0.0, 0.0, 0.0)
    ) -> tuple[bool, bool, float]:
        """Eq. (1) RK4 step of one state ``s`` (list of 13 floats, in place): the reference
        :func:`sim.dynamics.rk4_inplace`. Returns (on_ground, touchdown, touchdown_speed_m_s)."""
        return rk4_inplace(s, thrust_n, tau, dt_s, self.af, self.ground_z_m, ext)

    def step(self, x: np.ndarray, thrust_n, dt_s: float, external_force_n=None) -> np.ndarray:
        """Torque (eq. 16) then RK4 (eq. 1) for every vehicle; x (13, n) in place. Returns τ (3, n)."""
        tau_all = np.empty((3, self.n))
        cols = x.T.tolist()
        ext = None if external_force_n is None else np.asarray(external_force_n, dtype=float).T.tolist()
        for i, s in enumerate(cols):
            tau = self.torque(i, s[6:10], s[10:13])
            tau_all[:, i] = tau
            self.rk4(s, float(thrust_n[i]), tau, dt_s, ext[i] if ext is not None else (0.0, 0.0, 0.0))
        x[...] = np.array(cols).T
        return tau_all


class CompiledInnerLoop:
    """:class:`ScalarInnerLoop`'s step (eq. 16 then eq. 1 RK4, same arithmetic in the same
    order) in the compiled ``sim/_inner_c.c``, for all vehicles over many physics steps per call.

    State ``xs`` (n, 13) per vehicle (``xs.T`` is the (13, n) layout of the other classes, as a
    view); ``ext`` (n, 3) external force [N, ENU]; ``tau`` (n, 3) the torque of the last step.
    Raises RuntimeError when the extension is not built (:data:`COMPILED_INNER`).
    """

    def __init__(self, gains: AttitudeGains, af: Airframe, n: int, ground_z_m: float = 0.0):
        from flightd.control.attitude import AttitudeController

        if _inner_c is None:
            raise RuntimeError("the compiled inner step (sim/_inner_c.c) is not built in this install")
        ctrl = AttitudeController(gains, af.inertia_kg_m2)  # validates gains and inertia
        g = ctrl.gains
        self.n = int(n)
        airframe = [af.mass_kg, af.gravity_m_s2, af.max_thrust_n, *af._tau_max, *af._j]
        eq16 = [*ctrl._krkc, *ctrl._kc, *ctrl._kd, *ctrl._jkr, g.d_xy, g.d_z, g.c_xy, g.c_z]
        self.consts = np.array(
            [*airframe, *eq16, ground_z_m],
            dtype=float,
        )
        if self.consts.size != _inner_c.CONSTS:  # pragma: no cover - source and build disagree
            raise RuntimeError(
                f"compiled inner step expects {_inner_c.CONSTS} constants, got {self.consts.size}"
            )
        self.xs = np.zeros((self.n, 13))
        self.qd = np.zeros((self.n, 4))
        self.qd[:, 0] = 1.0
        self.tau = np.zeros((self.n, 3))
        self.ext = np.zeros((self.n, 3))

    def set_reference(self, q_d: np.ndarray) -> None:
        """q_d (4, n) desired attitudes (FLU→ENU)."""
        self.qd[...] = np.asarray(q_d, dtype=float).reshape(4, self.n).T

    def run(self, thrust_n: np.ndarray, steps: int, dt_s: float) -> None:
        """``steps`` physics steps of ``dt_s`` with thrust (n,) [N], q_d and ext held."""
        _inner_c.eq16_rk4(
            self.xs,
            self.qd,
            np.ascontiguousarray(thrust_n, dtype=float),
            self.ext,
            self.consts,
            steps,
            dt_s,
            self.tau,
        )


class _CompiledOwnPlant:
    """What :class:`CompiledPx4Plant` and :class:`CompiledArduPilotPlant` share: state ``x``
    (n, state width) whose first 13 columns are the rigid body (``x[:, :13].T`` is the (13, n)
    layout), commands ``qd`` (n, 4) desired attitudes, ``thrust_norm`` (n,) 0..1 collective (the
    autopilot's linearised command), ``ext`` (n, 3) external force [N, ENU] (not felt on the
    ground, as in SimVehicle), ``tau`` (n, 3) the motors' torque of the last step [N m, FLU]."""

    #: the column of ``x`` that is 1 while the vehicle is on the ground
    ground_column: int

    def _alloc(self, n: int, width: int) -> None:
        self.n = int(n)
        self.x = np.zeros((self.n, width))
        self.x[:, 6] = 1.0
        self.qd = np.zeros((self.n, 4))
        self.qd[:, 0] = 1.0
        self.tau = np.zeros((self.n, 3))
        self.ext = np.zeros((self.n, 3))

    @property
    def on_ground(self) -> np.ndarray:
        """(n,) bool: on the ground after the last step."""
        return self.x[:, self.ground_column] != 0.0

    def set_reference(self, q_d: np.ndarray) -> None:
        """q_d (4, n) desired attitudes (FLU→ENU)."""
        self.qd[...] = np.asarray(q_d, dtype=float).reshape(4, self.n).T

    def run(self, thrust_norm: np.ndarray, steps: int, dt_s: float) -> None:
        """``steps`` physics steps of ``dt_s`` with thrust_norm (n,), q_d and ext held (the
        flavour's compiled step, ``self._step``, set by the subclass)."""
        thrust = np.ascontiguousarray(thrust_norm, dtype=float)
        self._step(self.x, self.qd, thrust, self.ext, self.consts, steps, dt_s, self.tau)

    def _check(self, expected: int, what: str) -> None:
        if self.consts.size != expected:  # pragma: no cover - source and build disagree
            raise RuntimeError(f"compiled {what} expects {expected} constants, got {self.consts.size}")


def _airframe_consts(af: Airframe, ground_z_m: float) -> list[float]:
    """The P_MASS..P_GROUND constants of sim/_inner_c.c (both own plants start with them)."""
    out = [af.mass_kg, af.gravity_m_s2, af.max_thrust_n, *af._tau_max, *af._j]
    out += [float(v) for v in af.rotor_drag_n_s_m]
    out += [af.motor_time_constant_s, af.thrust_curve_fac, af.thrust_scale, af.thrust_sag_per_min]
    return [*out, float(ground_z_m)]


def px4_consts(af: Airframe, inner, curve_fac: float, ground_z_m: float = 0.0) -> np.ndarray:
    """The constants of sim/_inner_c.c's PX4 plant: the airframe, the gains of ``inner`` (a
    :class:`sim.inner.px4.Px4InnerLoop`) and the autopilot's thrust-curve parameter ``curve_fac``."""
    from sim.actuators import MIX_FACTORS
    from sim.inner.px4 import _I_FACTOR_RATE_RAD_S

    att, rate = inner.att, inner.rate
    px4 = [att.yaw_w, *att.gain, *att.rate_max_rad_s, *rate.kp, *rate.ki, *rate.kd, *rate.kff]
    px4 += [*rate.int_lim, rate.gyro_cutoff_hz, rate.dgyro_cutoff_hz, *MIX_FACTORS["px4"]]
    px4 += [float(curve_fac), _I_FACTOR_RATE_RAD_S]
    return np.array([*_airframe_consts(af, ground_z_m), *px4], dtype=float)


def ardupilot_consts(af: Airframe, inner, curve_fac: float, ground_z_m: float = 0.0) -> np.ndarray:
    """The constants of sim/_inner_c.c's ArduPilot plant: the airframe, the gains of ``inner`` (a
    :class:`sim.inner.ardupilot.ArduPilotInnerLoop`) and the autopilot's thrust-curve parameter."""
    from sim.actuators import MIX_FACTORS
    from sim.inner import ardupilot as ap

    att, rate = inner.att, inner.rate
    k = [att.input_tc_s, 1.0 if att.ff_enabled else 0.0, *att.ang_p, *att.accel_max, *att.rate_max]
    k += [ap._ACCEL_RP_MIN, ap._ACCEL_RP_MAX, ap._ACCEL_Y_MIN, ap._ACCEL_Y_MAX, ap._THRUST_ERROR_RAD]
    k += [*rate.kp, *rate.ki, *rate.kd, *rate.kff, *rate.imax, *rate.fltt, *rate.flte, *rate.fltd]
    k += [*MIX_FACTORS["ardupilot"], float(curve_fac)]
    return np.array([*_airframe_consts(af, ground_z_m), *k], dtype=float)


class CompiledPx4Plant(_CompiledOwnPlant):
    """PX4's own inner loop (:class:`sim.inner.px4.Px4InnerLoop`), the mixer, the lagging motors,
    rotor drag and the rigid body (:class:`sim.plant.InnerLoopPlant` as
    :class:`sim.vehicle.SimVehicle` steps it) in ``sim/_inner_c.c``, for all vehicles over many
    physics steps per call; the same arithmetic in the same order.

    State ``x`` (n, PX4_STATE): the 13 rigid-body values, then the rate controller's filters and
    integrator, the motors and the mixer's saturation flags; the rest as
    :class:`_CompiledOwnPlant`. Raises RuntimeError when the extension is not built.
    """

    def __init__(self, af: Airframe, n: int, params=None, ground_z_m: float = 0.0):
        from sim.inner.px4 import Px4InnerLoop

        if _inner_c is None:
            raise RuntimeError("the compiled inner step (sim/_inner_c.c) is not built in this install")
        self.consts = px4_consts(af, Px4InnerLoop(params), af.thrust_curve_fac, ground_z_m)
        self._check(_inner_c.PX4_CONSTS, "PX4 plant")
        self.ground_column = _inner_c.PX4_GROUND
        self._step = _inner_c.px4_plant
        self._alloc(n, _inner_c.PX4_STATE)


class CompiledArduPilotPlant(_CompiledOwnPlant):
    """ArduCopter's own inner loop (:class:`sim.inner.ardupilot.ArduPilotInnerLoop`: input
    shaping, angle P, AC_PID rate loops), ArduPilot's mixer factors, the lagging motors, rotor
    drag and the rigid body (:class:`sim.plant.InnerLoopPlant` with ``inner_loop="ardupilot"``
    as :class:`sim.vehicle.SimVehicle` steps it) in ``sim/_inner_c.c``, for all vehicles over many
    physics steps per call; the same arithmetic in the same order.

    State ``x`` (n, AP_STATE): the 13 rigid-body values, then the mixer's, motors' and ground
    state, then the attitude target, its rate, the rate loops' integrators and filters; the rest
    as :class:`_CompiledOwnPlant`. ``params``: ArduPilot parameter names (defaults: Copter's).
    Raises RuntimeError when the extension is not built.
    """

    def __init__(self, af: Airframe, n: int, params=None, ground_z_m: float = 0.0):
        from sim.inner.ardupilot import ArduPilotInnerLoop

        if _inner_c is None:
            raise RuntimeError("the compiled inner step (sim/_inner_c.c) is not built in this install")
        self.consts = ardupilot_consts(af, ArduPilotInnerLoop(params), af.thrust_curve_fac, ground_z_m)
        self._check(_inner_c.AP_CONSTS, "ArduPilot plant")
        self.ground_column = _inner_c.AP_GROUND
        self._step = _inner_c.ardupilot_plant
        self._alloc(n, _inner_c.AP_STATE)
