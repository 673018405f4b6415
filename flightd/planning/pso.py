"""Particle swarm optimisation of a 2-D displacement under a sum of distance-residual terms.

Pure, no I/O; runs on the caller's thread (the daemon's planner thread).

The surround planner's cost (eq. 21 with the additions documented in docs/planner.md) is, for a
horizontal displacement ``h`` (complex number ``h = h_east + 1j h_north``, metres)::

    Λ(h) = Σ_k wb_k | |c_k - h| - d_k |   (k < mb: "residual" rows)
         + Σ_k wa_k   |c_k - h|           (every row k < m: "distance" rows)
         + const

Every term of the planner has this shape: the target and spacing terms of eq. (21) with
``f = |.|`` (residual rows), the tie-break ``λ|h - η|`` (a distance row with d = 0) and the
collision hinge ``κ max(0, s - |c - h|) = κ/2 (| |c-h| - s | - (|c-h| - s))`` (a residual row
and a distance row on the same centre). :class:`DistanceCost` holds those rows; :class:`SwarmSolver`
minimises one over the box ``|Re h|, |Im h| <= h_max``.

The solver is the global-best PSO (Kennedy 2010) with per-dimension random factors,
``v ← w v + c1 r1 ∘ (pbest - x) + c2 r2 ∘ (gbest - x)``, ``x ← clip(x + v)``, written without a
velocity array: with ``v_k = x_k - x_{k-1}`` the update is the second-order recurrence
``x_{k+1} = (1 + w - c1 r1 - c2 r2) x_k - w x_{k-1} + c1 r1 pbest + c2 r2 gbest`` followed by the
clip, so a particle stopped by the box wall loses its outward velocity (absorbing wall). The
NumPy code is written for a small swarm called 20 times a second, where NumPy's per-call overhead,
not arithmetic, dominates: buffers are preallocated, every ufunc writes in place (positional
``out``), the random factors of all iterations are computed in one pass, distances are complex
``abs`` of a real (vectorised) subtraction, the update is one stacked multiply over
``[x_a, x_b, pbest, gbest]`` and two adds.

Random factors: each call draws one 64-bit key from the seeded ``numpy.random.Generator`` and
expands it into a counter-based stream: word ``i`` = splitmix64(key + (i + 1) γ) (γ the 64-bit
golden ratio), whose two 32-bit halves are factors 2i and 2i + 1 (:func:`stream`), laid out as
r1 (it, 2p), r2 (it, 2p), the initial positions (2p) and velocities (2p). The stream is a
plain function of the key, so the compiled kernel computes each factor where it uses it instead
of reading a drawn array, and both kernels see the same numbers.

Even so each iteration is a dozen NumPy calls whose fixed overhead dominates (timings:
benchmarks/RESULTS.md), so an optional C kernel (``_pso_c.c``, built by setup.py when a
compiler is present) runs the same loops on the same stream; both kernels consume the RNG
identically and agree to rounding. :func:`minimize_reference` is the C kernel's loop in plain
Python, operation for operation (``math.sqrt`` of the same sums, the same order): the C agrees
with it bit for bit. ``SwarmSolver(kernel="numpy")`` forces the NumPy kernel,
``kernel="python"`` the plain-Python reference (slow: for tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightd.compiled import optional_extension
from flightd.numeric import ufunc_clip

_clip = ufunc_clip()

#: the kernel signature and random stream this module calls; a build of another source is not used
C_API = 3
# the optional compiled kernel (setup.py); the NumPy kernel below is the reference
_pso_c = optional_extension("flightd.planning._pso_c", C_API)

#: which kernels this install has
KERNELS = ("c", "numpy", "python") if _pso_c is not None else ("numpy", "python")

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S32 = (np.uint64(k) for k in (30, 27, 31, 32))
_LO32 = np.uint64(0xFFFFFFFF)


def stream(key: int, n: int, out: np.ndarray | None = None) -> np.ndarray:
    """Factors 0..n-1 of the counter-based stream of ``key`` (uint64), each in [0, 1); (n,) float64.

    Word i = splitmix64(key + (i + 1) γ); factors 2i and 2i + 1 are its high and low 32-bit
    halves times 2⁻³². Exactly what ``_pso_c.c`` computes (uint64 arithmetic wraps modulo 2⁶⁴ in
    both); 32 bits of resolution are ample for the swarm's random factors.
    """
    words = (n + 1) // 2
    z = np.arange(1, words + 1, dtype=np.uint64)
    z *= _GAMMA
    z += np.uint64(key)
    z ^= z >> _S30
    z *= _MIX1
    z ^= z >> _S27
    z *= _MIX2
    z ^= z >> _S31
    halves = np.empty((words, 2), dtype=np.uint64)
    np.right_shift(z, _S32, out=halves[:, 0])
    np.bitwise_and(z, _LO32, out=halves[:, 1])
    if out is None:
        out = np.empty(n)
    np.multiply(halves.reshape(-1)[:n], 2.0**-32, out=out)
    return out


@dataclass
class DistanceCost:
    """Rows of the structured cost (see module docstring).

    centres: (m,) complex, metres in h-space (ENU east + 1j north). d_m: (mb,) target distances
    of the first ``mb`` rows. wb: (mb,) weights of the residual terms. wa: (m,) weights of the
    plain distance terms (0 where unused). const: added to every value.
    """

    centres: np.ndarray
    d_m: np.ndarray
    wb: np.ndarray
    wa: np.ndarray
    const: float = 0.0

    def __post_init__(self):
        self.centres = np.asarray(self.centres, dtype=np.complex128).reshape(-1)
        self.d_m = np.asarray(self.d_m, dtype=float).reshape(-1)
        self.wb = np.asarray(self.wb, dtype=float).reshape(-1)
        self.wa = np.asarray(self.wa, dtype=float).reshape(-1)
        m, mb = self.centres.size, self.d_m.size
        if self.wb.size != mb or self.wa.size != m or mb > m or m == 0:
            raise ValueError(
                f"DistanceCost shapes disagree: {m} centres, {mb} distances, "
                f"{self.wb.size} residual weights, {self.wa.size} distance weights"
            )

    @classmethod
    def from_rows(cls, centres: list, d_m: list, wb: list, wa: list, const: float = 0.0) -> DistanceCost:
        """The cost from Python lists (complex centres, floats), with the same shape checks.
        ``d_m``, ``wb`` and ``wa`` become views of one array."""
        m, mb = len(centres), len(d_m)
        if len(wb) != mb or len(wa) != m or mb > m or m == 0:
            raise ValueError(
                f"DistanceCost shapes disagree: {m} centres, {mb} distances, "
                f"{len(wb)} residual weights, {len(wa)} distance weights"
            )
        obj = cls.__new__(cls)
        obj.centres = np.array(centres, dtype=np.complex128)
        w = np.array(d_m + wb + wa, dtype=float)  # one conversion; the three are views of it
        obj.d_m, obj.wb, obj.wa = w[:mb], w[mb : 2 * mb], w[2 * mb :]
        obj.const = const
        return obj

    @property
    def rows(self) -> int:
        return int(self.centres.size)

    def values(self, h) -> np.ndarray:
        """Λ at displacements ``h``: complex array of any shape, or real (..., 2). Returns Λ per h."""
        h = np.asarray(h)
        if not np.iscomplexobj(h):
            h = h[..., 0] + 1j * h[..., 1]
        dist = np.abs(self.centres.reshape((-1,) + (1,) * h.ndim) - h)
        mb = self.d_m.size
        res = np.abs(dist[:mb] - self.d_m.reshape((-1,) + (1,) * h.ndim))
        return np.tensordot(self.wb, res, axes=(0, 0)) + np.tensordot(self.wa, dist, axes=(0, 0)) + self.const

    def value_at(self, h: complex) -> float:
        """Λ at one displacement ``h`` (complex, metres) as plain floats: the rows in order, each
        distance ``abs(centre - h)`` (what ``_pso_c.plan_step`` computes, to the bit)."""
        mb = self.d_m.size
        d, wb = self.d_m.tolist(), self.wb.tolist()
        f = 0.0
        for k, (c, a) in enumerate(zip(self.centres.tolist(), self.wa.tolist(), strict=True)):
            dist = abs(c - h)
            if k < mb:
                f = (f + a * dist) + wb[k] * abs(dist - d[k])
            else:
                f += a * dist
        return f + self.const

    def __call__(self, h_xy) -> np.ndarray:
        """Λ for particles ``h_xy`` of shape (P, 2) [m]; shape (P,). (The signature pyswarms expects.)"""
        return self.values(np.asarray(h_xy, dtype=float))


_M64 = (1 << 64) - 1


def _word(key: int, i: int) -> int:
    """splitmix64 of word ``i`` of the stream of ``key`` (see :func:`stream`), Python integers."""
    z = (key + (i + 1) * 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def _cost_all(px, py, cen, d, wb, wa, mb):
    """Costs (without the constant) of particles (px[i], py[i]): rows outer, in order, as the C."""
    f = [0.0] * len(px)
    sqrt = math.sqrt
    for k, (cx, cy) in enumerate(cen):
        a = wa[k]
        if k < mb:
            b, dk = wb[k], d[k]
            for i, (x, y) in enumerate(zip(px, py, strict=True)):
                dx, dy = cx - x, cy - y
                dist = sqrt(dx * dx + dy * dy)
                f[i] = (f[i] + a * dist) + b * abs(dist - dk)
        else:
            for i, (x, y) in enumerate(zip(px, py, strict=True)):
                dx, dy = cx - x, cy - y
                f[i] += a * sqrt(dx * dx + dy * dy)
    return f


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


def minimize_reference(
    cost: DistanceCost, key: int, seeds, h: float, settings: SwarmSettings, out=None
) -> tuple[complex, float]:
    """The C kernel (``_pso_c.minimize``) in plain Python: the same loops, the same operations in
    the same order, so the same floats to the bit. Returns ``(h*, Λ(h*) without the constant)``.
    ``out``: an optional list that receives the final 7p floats of the C's ``out`` buffer
    (x_a, y_a, x_b, y_b, pbest x, pbest y, pbest costs)."""
    p, it = settings.particles, settings.iterations
    w, c1, c2 = settings.inertia, settings.cognitive, settings.social
    cen = [(z.real, z.imag) for z in cost.centres.tolist()]
    d, wb, wa, mb = cost.d_m.tolist(), cost.wb.tolist(), cost.wa.tolist(), cost.d_m.size
    two32 = 2.0**-32
    w2, wx = it * p, 2 * it * p
    wv = wx + p
    ax, ay, bx, by = [0.0] * p, [0.0] * p, [0.0] * p, [0.0] * p
    for i in range(p):
        zx, zv = _word(key, wx + i), _word(key, wv + i)
        ax[i] = (zx >> 32) * two32 * (2.0 * h) - h
        ay[i] = (zx & 0xFFFFFFFF) * two32 * (2.0 * h) - h
        bx[i] = ((zv >> 32) * two32 - 0.5) * -h + ax[i]
        by[i] = ((zv & 0xFFFFFFFF) * two32 - 0.5) * -h + ay[i]
    for i, z in enumerate(list(seeds)[:p]):
        z = complex(z)
        ax[i] = bx[i] = _clamp(z.real, -h, h)
        ay[i] = by[i] = _clamp(z.imag, -h, h)
    pbc = _cost_all(ax, ay, cen, d, wb, wa, mb)
    px, py = list(ax), list(ay)
    gi = 0
    for i in range(p):
        if pbc[i] < pbc[gi]:
            gi = i
    gcost, gx, gy = pbc[gi], px[gi], py[gi]
    for k in range(it):
        odd = k & 1
        nx, ny = (ax, ay) if odd else (bx, by)
        newx, newy = [0.0] * p, [0.0] * p
        for i in range(p):
            z1, z2 = _word(key, k * p + i), _word(key, w2 + k * p + i)
            k2x, k2y = (z1 >> 32) * two32 * c1, (z1 & 0xFFFFFFFF) * two32 * c1
            k3x, k3y = (z2 >> 32) * two32 * c2, (z2 & 0xFFFFFFFF) * two32 * c2
            phx, phy = (1.0 + w) - (k2x + k3x), (1.0 + w) - (k2y + k3y)
            kax, kbx = (-w, phx) if odd else (phx, -w)
            kay, kby = (-w, phy) if odd else (phy, -w)
            vx = (kax * ax[i] + k2x * px[i]) + (kbx * bx[i] + k3x * gx)
            vy = (kay * ay[i] + k2y * py[i]) + (kby * by[i] + k3y * gy)
            newx[i], newy[i] = _clamp(vx, -h, h), _clamp(vy, -h, h)
        nx[:], ny[:] = newx, newy
        f = _cost_all(nx, ny, cen, d, wb, wa, mb)
        bi = -1
        for i in range(p):
            if f[i] < pbc[i]:
                pbc[i], px[i], py[i] = f[i], nx[i], ny[i]
            if bi < 0 or pbc[i] < pbc[bi]:
                bi = i
        if pbc[bi] < gcost:
            gcost, gx, gy = pbc[bi], px[bi], py[bi]
    if out is not None:
        out[:] = ax + ay + bx + by + px + py + pbc
    return complex(gx, gy), gcost


@dataclass(frozen=True)
class SwarmSettings:
    """particles, iterations (fixed budget), inertia w, cognitive c1, social c2."""

    particles: int = 40
    iterations: int = 30
    inertia: float = 0.7
    cognitive: float = 1.5
    social: float = 1.5


class _RowBuffers:
    """Cost buffers for a given number of rows (cached per (m, mb)), one set per x row."""

    def __init__(self, m: int, mb: int, x_rows: tuple[np.ndarray, np.ndarray], p: int):
        # real (not complex) subtraction: NumPy vectorises it, complex subtraction it does not
        self.ct = np.empty((m, 2 * p))
        self.ctc = self.ct.view(np.complex128)
        # stride-0 views: they follow the swarm's x rows in place
        self.xb = tuple(np.broadcast_to(x, (m, 2 * p)) for x in x_rows)
        self.diff = np.empty((m, 2 * p))
        self.diffc = self.diff.view(np.complex128)
        self.ab = np.empty((m + mb, p))
        self.dist = self.ab[:m]
        self.dist_b = self.ab[:mb]
        self.res = self.ab[m:]
        self.dt = np.empty((mb, p))
        self.w = np.empty(m + mb)


class SwarmSolver:
    """Reusable PSO for :class:`DistanceCost` over a square box. Not thread-safe (owns buffers).

    ``rng`` is a ``numpy.random.Generator``; the sequence of results is a function of its seed and
    the inputs only.
    """

    def __init__(self, settings: SwarmSettings, rng: np.random.Generator, kernel: str = "auto"):
        s = settings
        if kernel not in ("auto", "c", "numpy", "python"):
            raise ValueError(f"kernel must be auto, c, numpy or python (got {kernel!r})")
        if kernel == "c" and _pso_c is None:
            raise ValueError("the compiled PSO kernel is not built in this install (kernel='c')")
        #: "c", "numpy" or "python": the same algorithm and RNG use; C avoids NumPy's per-call
        #: overhead, "python" is the C's plain-Python reference
        if kernel == "auto":
            kernel = "c" if _pso_c is not None else "numpy"
        self.kernel = kernel
        if s.particles < 2 or s.iterations < 1:
            raise ValueError(
                f"swarm needs >= 2 particles and >= 1 iteration (got {s.particles}, {s.iterations})"
            )
        self.settings = s
        self.rng = rng
        self._raw = rng.bit_generator.random_raw  # one uint64 key per call
        p, it = s.particles, s.iterations
        self._p = p
        two_p = 2 * p
        # rows: x_a, x_b (current and previous positions, roles alternate), pbest, gbest (repeated)
        self._s = np.zeros((4, two_p))
        self._xa, self._xb, self._pb, self._gb = self._s
        self._xac = self._xa.view(np.complex128)
        self._xbc = self._xb.view(np.complex128)
        self._pbc = self._pb.view(np.complex128)
        self._gbc = self._gb.view(np.complex128)
        self._t = np.empty((4, two_p))
        self._pair = np.empty((2, two_p))
        # per-iteration coefficients of [x_a, x_b, pbest, gbest]
        self._k = np.empty((it, 4, two_p))
        self._k[0::2, 1] = -s.inertia  # the x_{k-1} coefficient; x_k's is written per call
        self._k[1::2, 0] = -s.inertia
        self._phi = np.empty((it, two_p))
        self._one_w = np.array(1.0 + s.inertia)
        self._kviews = [self._k[i] for i in range(it)]
        self._rand = np.empty((2 * it + 2) * two_p)
        self._r1 = self._rand[: it * two_p].reshape(it, two_p)
        self._r2 = self._rand[it * two_p : 2 * it * two_p].reshape(it, two_p)
        self._u_x = self._rand[2 * it * two_p : (2 * it + 1) * two_p]
        self._u_v = self._rand[(2 * it + 1) * two_p :]
        self._lo = np.empty(two_p)
        self._hi = np.empty(two_p)
        self._f = np.empty(p)
        self._pbcost = np.empty(p)
        self._mask = np.empty(p, dtype=bool)
        self._rows: dict[tuple[int, int], _RowBuffers] = {}

    def _buffers(self, cost: DistanceCost) -> _RowBuffers:
        key = (cost.rows, cost.d_m.size)
        b = self._rows.get(key)
        if b is None:
            b = _RowBuffers(key[0], key[1], (self._xa, self._xb), self._p)
            self._rows[key] = b
        return b

    def minimize(self, cost: DistanceCost, h_max_m: float, seeds=()) -> tuple[complex, float]:
        """Minimise ``cost`` over ``|Re h|, |Im h| <= h_max_m``; returns ``(h*, Λ(h*))``.

        ``seeds``: complex candidates (warm start) placed as the first particles (clipped into the
        box, at rest). All other particles start uniformly in the box with random velocities.
        """
        s = self.settings
        key = self._raw()
        if self.kernel == "c":
            h, best = _pso_c.minimize(
                cost.centres.view(np.float64),
                cost.d_m,
                cost.wb,
                cost.wa,
                key,
                seeds if type(seeds) is list or type(seeds) is tuple else list(seeds),
                h_max_m,
                self._p,
                s.iterations,
                s.inertia,
                s.cognitive,
                s.social,
            )
            return h, best + cost.const
        if self.kernel == "python":
            h, best = minimize_reference(cost, int(key), seeds, h_max_m, s)
            return h, best + cost.const
        b = self._buffers(cost)
        m = cost.rows
        b.ctc[:] = cost.centres[:, None]
        b.dt[:] = cost.d_m[:, None]
        b.w[:m] = cost.wa
        b.w[m:] = cost.wb
        lo, hi = self._lo, self._hi
        lo.fill(-h_max_m)
        hi.fill(h_max_m)

        stream(int(key), self._rand.size, out=self._rand)
        k = self._k
        # even iterations: x_a is current, x_b previous -> new x into x_b; odd: the other way
        np.multiply(self._r1, s.cognitive, out=k[:, 2])
        np.multiply(self._r2, s.social, out=k[:, 3])
        phi = self._phi
        np.add(k[:, 2], k[:, 3], out=phi)
        np.subtract(self._one_w, phi, out=phi)
        k[0::2, 0] = phi[0::2]
        k[1::2, 1] = phi[1::2]

        xa, xb = self._xa, self._xb
        np.multiply(self._u_x, 2.0 * h_max_m, out=xa)
        xa -= h_max_m
        # previous position = x - v0, v0 uniform in ±h_max/2
        np.subtract(self._u_v, 0.5, out=xb)
        xb *= -h_max_m
        xb += xa
        for i, c in enumerate(seeds):
            if i >= self._p:
                break
            z = complex(min(max(c.real, -h_max_m), h_max_m), min(max(c.imag, -h_max_m), h_max_m))
            self._xac[i] = z
            self._xbc[i] = z

        f, pbcost, mask = self._f, self._pbcost, self._mask
        ct, diff, diffc, ab, dist, dist_b, res, dt, wv = (
            b.ct,
            b.diff,
            b.diffc,
            b.ab,
            b.dist,
            b.dist_b,
            b.res,
            b.dt,
            b.w,
        )
        sub, absolute, dot, add, mul, less, minimum, putmask = (
            np.subtract,
            np.absolute,
            np.dot,
            np.add,
            np.multiply,
            np.less,
            np.minimum,
            np.putmask,
        )
        clip = _clip
        # cost of the initial swarm
        sub(ct, b.xb[0], diff)
        absolute(diffc, dist)
        sub(dist_b, dt, res)
        absolute(res, res)
        dot(wv, ab, pbcost)
        self._pb[:] = xa
        gi = int(pbcost.argmin())
        gcost = float(pbcost[gi])
        self._gbc.fill(self._pbc[gi])

        sv, t, pbc, gbc, pair = self._s, self._t, self._pbc, self._gbc, self._pair
        t_lo, t_hi = t[:2], t[2:]
        p0, p1 = pair
        # per parity: (row receiving the new x, its complex view, its broadcast view)
        roles = ((xb, self._xbc, b.xb[1]), (xa, self._xac, b.xb[0]))
        for i, kk in enumerate(self._kviews):
            x_new, x_newc, x_bc = roles[i & 1]
            mul(kk, sv, t)
            add(t_lo, t_hi, pair)  # two sums in one call
            add(p0, p1, x_new)
            clip(x_new, lo, hi, x_new)
            sub(ct, x_bc, diff)
            absolute(diffc, dist)
            sub(dist_b, dt, res)
            absolute(res, res)
            dot(wv, ab, f)
            less(f, pbcost, mask)
            minimum(pbcost, f, out=pbcost)
            putmask(pbc, mask, x_newc)
            gi = pbcost.argmin()
            if pbcost[gi] < gcost:
                gcost = float(pbcost[gi])
                gbc.fill(pbc[gi])
        return complex(gbc[0]), gcost + cost.const
