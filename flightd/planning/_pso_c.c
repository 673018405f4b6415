/*
 * Compiled planner step of flightd.planning (optional extension; thread: the caller's, the
 * planner thread in the daemon). Two entry points:
 *
 * minimize: the inner loop of flightd.planning.pso.SwarmSolver.minimize. The same global-best
 * PSO and the same structured cost as pso.py, written as plain loops: at 40 particles x 30
 * iterations NumPy spends its time in per-call overhead, not in arithmetic. The random factors
 * come from the counter-based stream of pso.py (:func:`stream`: factors 2i and 2i + 1 are the
 * high and low 32-bit halves of splitmix64(key + (i + 1) * golden gamma), times 2^-32), computed
 * here as they are used. pso.minimize_reference is this loop in plain Python, operation for
 * operation: the two agree bit for bit (tests/test_planner_step_c.py); the NumPy kernel of
 * pso.py runs the same algorithm on the same stream and agrees to rounding (NumPy's dot sums in
 * another order, its abs is hypot). Particles are stored as separate east and north arrays, so
 * the cost loop over particles vectorises. No NumPy headers: arrays arrive through the buffer
 * protocol.
 *
 * minimize(centres, d, wb, wa, key, seeds, h_max, particles, iterations, inertia, c1, c2[, out])
 *   centres: float64 (m, 2)  [east, north] per row         d, wb: float64 (mb,)   wa: float64 (m,)
 *   key:     unsigned 64-bit int; the stream holds r1 (it, 2p), r2 (it, 2p), u_x (2p), u_v (2p)
 *   seeds:   sequence of complex (east + 1j north) warm-start particles (the first p are used)
 *   out:     optional writable float64 (7p,): the final x_a, y_a, x_b, y_b, pbest x, pbest y
 *            and pbest costs (for the tests)
 * returns (h as complex, cost_without_const)
 *
 * plan_step: one whole SurroundPlanner.plan step (surround.py: the inputs read, the radial trim,
 * the base on its leash, the cost rows of SurroundPlanner._cost, the PSO above, the disc
 * projection, the yaw) in one call, the same arithmetic as the Python in the same order (complex
 * products and quotients as CPython forms them, abs(complex) as hypot, Python's float %, min,
 * max, math.atan2's special cases). It handles the daemon's inputs: positions as tuples or lists
 * of 2 or 3 finite Python floats, a dict of int ids, obstacles in a list or tuple. For anything
 * else (another type, a non-finite or huge value, a value where the Python would raise) it
 * returns None before it changes anything or draws from the RNG, and the Python path runs.
 * The module's API constant (3) names these signatures and the stream.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

static int get_buf(PyObject *obj, Py_buffer *view, Py_ssize_t n, const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (view->itemsize != 8 || (view->format && strcmp(view->format, "d") != 0)) {
        PyErr_Format(PyExc_TypeError, "%s must be a contiguous float64 buffer", what);
        PyBuffer_Release(view);
        return -1;
    }
    if (n >= 0 && view->len / 8 != n) {
        PyErr_Format(PyExc_ValueError, "%s has %zd values, expected %zd", what, view->len / 8, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

#define SM_GAMMA 0x9E3779B97F4A7C15ULL

/* splitmix64 of word i of the stream of key; its two halves are factors 2i and 2i + 1 */
static inline unsigned long long stream_word(unsigned long long key, unsigned long long i) {
    unsigned long long z = key + (i + 1ULL) * SM_GAMMA;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static inline double hi_u(unsigned long long z) { return (double)(z >> 32) * 0x1.0p-32; }
static inline double lo_u(unsigned long long z) { return (double)(z & 0xFFFFFFFFULL) * 0x1.0p-32; }

static inline double clampd(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* f[i] = cost of particle (px[i], py[i]) without the constant; rows outer, particles inner (the
 * inner loops vectorise), each particle's sum in row order */
static void cost_all(const double *restrict px, const double *restrict py, double *restrict f, Py_ssize_t p,
                     const double *c, const double *d, const double *wb, const double *wa, Py_ssize_t m,
                     Py_ssize_t mb) {
    for (Py_ssize_t i = 0; i < p; i++) f[i] = 0.0;
    for (Py_ssize_t k = 0; k < m; k++) {
        const double cx = c[2 * k], cy = c[2 * k + 1], a = wa[k];
        if (k < mb) {
            const double b = wb[k], dk = d[k];
            for (Py_ssize_t i = 0; i < p; i++) {
                double dx = cx - px[i], dy = cy - py[i];
                double dist = sqrt(dx * dx + dy * dy); /* not hypot: slower, and metres never overflow */
                f[i] = (f[i] + a * dist) + b * fabs(dist - dk);
            }
        } else {
            for (Py_ssize_t i = 0; i < p; i++) {
                double dx = cx - px[i], dy = cy - py[i];
                f[i] += a * sqrt(dx * dx + dy * dy);
            }
        }
    }
}

/* The PSO on validated rows (see minimize). mem: 8p doubles of scratch laid out as x_a, y_a, x_b,
 * y_b, pbest x, pbest y, pbest costs, costs; sd: the first ns seeds as (east, north) pairs. The
 * best goes to (*gx_out, *gy_out); returns its cost without the constant. Needs no GIL. */
static double pso_run(const double *c, const double *d, const double *wb, const double *wa, Py_ssize_t m,
                      Py_ssize_t mb, unsigned long long key, const double *sd, Py_ssize_t ns, double h,
                      Py_ssize_t p, Py_ssize_t it, double w, double c1, double c2, double *mem, double *gx_out,
                      double *gy_out) {
    /* rows A and B (x_a, x_b of pso.py: current and previous, roles alternate), personal bests,
     * their costs, the costs of the new positions */
    double *ax = mem, *ay = mem + p, *bx = mem + 2 * p, *by = mem + 3 * p, *px = mem + 4 * p, *py = mem + 5 * p;
    double *pbc = mem + 6 * p, *f = mem + 7 * p;
    /* word offsets of r1 (it, p), r2 (it, p), u_x (p), u_v (p) in the stream */
    const unsigned long long w1 = 0, w2 = (unsigned long long)(it * p), wx = 2ULL * it * p, wv = wx + p;
    double gx, gy, gcost;
    for (Py_ssize_t i = 0; i < p; i++) {
        unsigned long long zx = stream_word(key, wx + i), zv = stream_word(key, wv + i);
        ax[i] = hi_u(zx) * (2.0 * h) - h;
        ay[i] = lo_u(zx) * (2.0 * h) - h;
        bx[i] = (hi_u(zv) - 0.5) * -h + ax[i];
        by[i] = (lo_u(zv) - 0.5) * -h + ay[i];
    }
    for (Py_ssize_t i = 0; i < ns; i++) {
        ax[i] = bx[i] = clampd(sd[2 * i], -h, h);
        ay[i] = by[i] = clampd(sd[2 * i + 1], -h, h);
    }
    cost_all(ax, ay, pbc, p, c, d, wb, wa, m, mb);
    Py_ssize_t gi = 0;
    for (Py_ssize_t i = 0; i < p; i++) {
        px[i] = ax[i];
        py[i] = ay[i];
        if (pbc[i] < pbc[gi]) gi = i;
    }
    gcost = pbc[gi];
    gx = px[gi];
    gy = py[gi];
    for (Py_ssize_t k = 0; k < it; k++) {
        /* even k: x_a is current, the new x goes into x_b; odd k: the other way round */
        double *nx = (k & 1) ? ax : bx, *ny = (k & 1) ? ay : by;
        const unsigned long long k1 = w1 + (unsigned long long)(k * p), k2w = w2 + (unsigned long long)(k * p);
        for (Py_ssize_t i = 0; i < p; i++) {
            unsigned long long z1 = stream_word(key, k1 + i), z2 = stream_word(key, k2w + i);
            double k2x = hi_u(z1) * c1, k2y = lo_u(z1) * c1, k3x = hi_u(z2) * c2, k3y = lo_u(z2) * c2;
            double phx = (1.0 + w) - (k2x + k3x), phy = (1.0 + w) - (k2y + k3y);
            double kax = (k & 1) ? -w : phx, kbx = (k & 1) ? phx : -w;
            double kay = (k & 1) ? -w : phy, kby = (k & 1) ? phy : -w;
            double vx = (kax * ax[i] + k2x * px[i]) + (kbx * bx[i] + k3x * gx);
            double vy = (kay * ay[i] + k2y * py[i]) + (kby * by[i] + k3y * gy);
            nx[i] = clampd(vx, -h, h);
            ny[i] = clampd(vy, -h, h);
        }
        cost_all(nx, ny, f, p, c, d, wb, wa, m, mb);
        Py_ssize_t bi = -1;
        for (Py_ssize_t i = 0; i < p; i++) {
            if (f[i] < pbc[i]) {
                pbc[i] = f[i];
                px[i] = nx[i];
                py[i] = ny[i];
            }
            if (bi < 0 || pbc[i] < pbc[bi]) bi = i;
        }
        if (pbc[bi] < gcost) {
            gcost = pbc[bi];
            gx = px[bi];
            gy = py[bi];
        }
    }
    *gx_out = gx;
    *gy_out = gy;
    return gcost;
}

static PyObject *minimize(PyObject *self, PyObject *args) {
    PyObject *oc, *od, *owb, *owa, *oseeds, *oout = Py_None;
    unsigned long long key;
    double h, w, c1, c2;
    Py_ssize_t p, it;
    if (!PyArg_ParseTuple(args, "OOOOKOdnnddd|O", &oc, &od, &owb, &owa, &key, &oseeds, &h, &p, &it, &w, &c1, &c2,
                          &oout))
        return NULL;
    if (p < 2 || it < 1) return PyErr_Format(PyExc_ValueError, "need >= 2 particles and >= 1 iteration");
    Py_buffer bc, bd, bwb, bwa, bout = {0};
    if (get_buf(oc, &bc, -1, "centres") < 0) return NULL;
    Py_ssize_t m = bc.len / 16;
    if (get_buf(od, &bd, -1, "d") < 0) goto fail_c;
    Py_ssize_t mb = bd.len / 8;
    if (mb > m || m == 0) {
        PyErr_Format(PyExc_ValueError, "%zd residual rows for %zd centres", mb, m);
        goto fail_d;
    }
    if (get_buf(owb, &bwb, mb, "wb") < 0) goto fail_d;
    if (get_buf(owa, &bwa, m, "wa") < 0) goto fail_wb;
    if (oout != Py_None) {
        if (PyObject_GetBuffer(oout, &bout, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) goto fail_wa;
        if (bout.itemsize != 8 || (bout.format && strcmp(bout.format, "d") != 0) || bout.len / 8 != 7 * p) {
            PyErr_Format(PyExc_ValueError, "out must be a writable float64 buffer of %zd values", 7 * p);
            PyBuffer_Release(&bout);
            goto fail_wa;
        }
    }

    const double *c = bc.buf, *d = bd.buf, *wb = bwb.buf, *wa = bwa.buf;
    double *mem = malloc(sizeof(double) * 10 * p);
    if (!mem) {
        PyErr_NoMemory();
        goto fail_out;
    }
    double *sd = mem + 8 * p; /* the warm-start particles */
    PyObject *seq = PySequence_Fast(oseeds, "seeds must be a sequence of complex numbers");
    if (!seq) goto fail_mem;
    Py_ssize_t ns = PySequence_Fast_GET_SIZE(seq);
    if (ns > p) ns = p;
    for (Py_ssize_t i = 0; i < ns; i++) {
        Py_complex z = PyComplex_AsCComplex(PySequence_Fast_GET_ITEM(seq, i));
        if (z.real == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            goto fail_mem;
        }
        sd[2 * i] = z.real;
        sd[2 * i + 1] = z.imag;
    }
    Py_DECREF(seq);
    double gx, gy, gcost;
    Py_BEGIN_ALLOW_THREADS
    gcost = pso_run(c, d, wb, wa, m, mb, key, sd, ns, h, p, it, w, c1, c2, mem, &gx, &gy);
    Py_END_ALLOW_THREADS
    if (bout.buf) {
        memcpy(bout.buf, mem, sizeof(double) * 7 * p);
        PyBuffer_Release(&bout);
    }
    free(mem);
    PyBuffer_Release(&bwa);
    PyBuffer_Release(&bwb);
    PyBuffer_Release(&bd);
    PyBuffer_Release(&bc);
    Py_complex hz = {gx, gy};
    return Py_BuildValue("Dd", &hz, gcost);

fail_mem:
    free(mem);
fail_out:
    if (bout.buf) PyBuffer_Release(&bout);
fail_wa:
    PyBuffer_Release(&bwa);
fail_wb:
    PyBuffer_Release(&bwb);
fail_d:
    PyBuffer_Release(&bd);
fail_c:
    PyBuffer_Release(&bc);
    return NULL;
}

/* ---- the whole planner step (plan_step) ---- */

/* SurroundPlanner's constants, in the order of surround._c_params */
enum {
    P_R, P_C, P_GAMMA, P_RHO, P_TIE, P_PERIOD, P_HMAX, P_OMEGA, P_CW, P_SPW, P_LEASH, P_SLOTG, P_LOOK, P_TRIMG,
    P_HINGE0, P_REACH0, P_ALT, P_W, P_C1, P_C2, N_FLOATS
};
typedef struct {
    double v[N_FLOATS];
    long long vid;
    Py_ssize_t particles, iterations;
    int feedforward, chord, disc;
} Params;

/* params(floats, vid, particles, iterations, feedforward, chord, disc) -> bytes for plan_step */
static PyObject *params(PyObject *self, PyObject *args) {
    PyObject *fl;
    Params P;
    memset(&P, 0, sizeof P);
    if (!PyArg_ParseTuple(args, "O!Lnnppp", &PyTuple_Type, &fl, &P.vid, &P.particles, &P.iterations, &P.feedforward,
                          &P.chord, &P.disc))
        return NULL;
    if (PyTuple_GET_SIZE(fl) != N_FLOATS)
        return PyErr_Format(PyExc_ValueError, "expected %d floats, got %zd", N_FLOATS, PyTuple_GET_SIZE(fl));
    for (int i = 0; i < N_FLOATS; i++) {
        P.v[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(fl, i));
        if (P.v[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    if (P.particles < 2 || P.iterations < 1)
        return PyErr_Format(PyExc_ValueError, "need >= 2 particles and >= 1 iteration");
    return PyBytes_FromStringAndSize((const char *)&P, sizeof P);
}

typedef struct {
    double re, im;
} cx;

/* CPython's complex arithmetic (Objects/complexobject.c), so that results match to the bit: a
 * float operand is the complex (x, 0.0) */
static inline cx c_add(cx a, cx b) { return (cx){a.re + b.re, a.im + b.im}; }
static inline cx c_sub(cx a, cx b) { return (cx){a.re - b.re, a.im - b.im}; }
static inline cx c_prod(cx a, cx b) { return (cx){a.re * b.re - a.im * b.im, a.re * b.im + a.im * b.re}; }
static inline cx c_scale(cx a, double s) { return c_prod(a, (cx){s, 0.0}); } /* a * s and s * a */
/* a / (s + 0j) for s != 0 (_Py_c_quot's branch |b.real| >= |b.imag|) */
static inline cx c_quot_real(cx a, double s) {
    const double ratio = 0.0 / s, denom = s + 0.0 * ratio;
    return (cx){(a.re + a.im * ratio) / denom, (a.im - a.re * ratio) / denom};
}

/* abs(z) as _Py_c_abs: 0 where CPython raises OverflowError */
static inline int c_abs(cx z, double *out) {
    if (!isfinite(z.re) || !isfinite(z.im)) {
        if (isinf(z.re)) *out = fabs(z.re);
        else if (isinf(z.im)) *out = fabs(z.im);
        else *out = NAN;
        return 1;
    }
    *out = hypot(z.re, z.im);
    return isfinite(*out);
}

/* math.atan2 (Modules/mathmodule.c m_atan2) and cmath.phase */
static double py_atan2(double y, double x) {
    if (isnan(x) || isnan(y)) return NAN;
    if (isinf(y)) {
        if (isinf(x)) {
            if (copysign(1., x) == 1.) return copysign(0.25 * M_PI, y);
            return copysign(0.75 * M_PI, y);
        }
        return copysign(0.5 * M_PI, y);
    }
    if (isinf(x) || y == 0.) {
        if (copysign(1., x) == 1.) return copysign(0., y);
        return copysign(M_PI, y);
    }
    return atan2(y, x);
}

/* Python's float % for w > 0 (Objects/floatobject.c float_rem) */
static inline double py_mod(double v, double w) {
    double mod = fmod(v, w);
    if (mod) {
        if ((w < 0) != (mod < 0)) mod += w;
    } else {
        mod = copysign(0.0, w);
    }
    return mod;
}

/* math.exp: 0 where CPython raises OverflowError */
static inline int py_exp(double x, double *out) {
    *out = exp(x);
    return !(isinf(*out) && isfinite(x));
}

/* inputs beyond this magnitude go to the Python (no sum or product of them can overflow) */
#define BIG 1e100

/* a position: a one-dimensional contiguous float64 buffer (a NumPy array) of 2 or 3 values */
static int read_xy_buffer(PyObject *o, cx *z) {
    Py_buffer b;
    if (PyObject_GetBuffer(o, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = b.ndim == 1 && b.itemsize == 8 && b.format && strcmp(b.format, "d") == 0 &&
             (b.shape[0] == 2 || b.shape[0] == 3);
    if (ok) {
        const double *v = b.buf;
        ok = fabs(v[0]) <= BIG && fabs(v[1]) <= BIG && (b.shape[0] == 2 || isfinite(v[2]));
        z->re = v[0];
        z->im = v[1];
    }
    PyBuffer_Release(&b);
    return ok;
}

/* a position: tuple or list of 2 or 3 finite Python floats (|x|, |y| <= BIG), or a float64
 * array of as many; 0: not handled */
static int read_xy(PyObject *o, cx *z) {
    if (!PyTuple_CheckExact(o) && !PyList_CheckExact(o)) return PyObject_CheckBuffer(o) && read_xy_buffer(o, z);
    Py_ssize_t n = PySequence_Fast_GET_SIZE(o);
    if (n != 2 && n != 3) return 0;
    PyObject **it = PySequence_Fast_ITEMS(o);
    for (Py_ssize_t i = 0; i < n; i++)
        if (!PyFloat_CheckExact(it[i])) return 0;
    double x = PyFloat_AS_DOUBLE(it[0]), y = PyFloat_AS_DOUBLE(it[1]);
    if (!(fabs(x) <= BIG && fabs(y) <= BIG)) return 0;
    if (n == 3 && !isfinite(PyFloat_AS_DOUBLE(it[2]))) return 0;
    z->re = x;
    z->im = y;
    return 1;
}

/* None or an exact complex */
static int read_opt_complex(PyObject *o, cx *z, int *have) {
    if (o == Py_None) {
        *have = 0;
        return 1;
    }
    if (!PyComplex_CheckExact(o)) return 0;
    Py_complex v = PyComplex_AsCComplex(o);
    z->re = v.real;
    z->im = v.imag;
    *have = 1;
    return 1;
}

static PyObject *math_hypot; /* math.hypot, for a yaw whose distance sits at the 1 cm bound */

static inline PyObject *complex_of(cx z) { return PyComplex_FromDoubles(z.re, z.im); }

#define NOT_HANDLED 1
#define FAILED -1

/* the step's work space: inputs and cost rows (capacity m_cap) */
typedef struct {
    Py_ssize_t np_, no, m, mb, m_cap;
    long long *ids;
    cx *q;      /* peers then obstacles */
    double *bear; /* the peers' bearings from the target */
    Py_ssize_t *order; /* the ring order: peer indices, -1 for this vehicle */
    double *cen, *d, *wb, *wa, *mem;
} Work;

/* plan_step(params, own, target, peers, obstacles, target_v, own_v, last_h, ref, last_yaw,
 *           radial_trim, raw, rows_only)
 * params: bytes of params(); last_h, ref: complex or None; last_yaw, radial_trim: float;
 * raw: the Generator's random_raw (called once, for the key, when the step is handled).
 * Returns None (not handled: nothing happened), or when rows_only
 *   (centres, d, wb, wa, const, (eta, omega_i, slot_angle, ring, spacing, n, target, ff, own, base), trim)
 * (lists; as SurroundPlanner._begin), else
 *   (h, value, p_d, yaw, trim, out, omega_i, slot_angle, n, ring, spacing)
 * with out the 10 floats [p_d (3), v_d (3), h (2), eta (2)] of PlanOutput. */
static PyObject *plan_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 13) return PyErr_Format(PyExc_TypeError, "plan_step takes 13 arguments (%zd given)", nargs);
    PyObject *oprm = args[0], *opeers = args[3], *oobs = args[4], *oraw = args[11];
    if (!PyBytes_CheckExact(oprm) || PyBytes_GET_SIZE(oprm) != (Py_ssize_t)sizeof(Params))
        return PyErr_Format(PyExc_TypeError, "plan_step: params must be the bytes of params()");
    Params P;
    memcpy(&P, PyBytes_AS_STRING(oprm), sizeof P);
    const double *v = P.v;
    int rows_only = PyObject_IsTrue(args[12]);
    if (rows_only < 0) return NULL;

    cx own, tgt, tv = {0, 0}, ov = {0, 0}, last_h = {0, 0}, ref = {0, 0};
    int have_tv = args[5] != Py_None, have_ov = args[6] != Py_None, have_last, have_ref;
    if (!read_xy(args[1], &own) || !read_xy(args[2], &tgt)) Py_RETURN_NONE;
    if (!PyDict_CheckExact(opeers)) Py_RETURN_NONE;
    Py_ssize_t np_ = PyDict_GET_SIZE(opeers), no = 0;
    PyObject **obs_items = NULL;
    if (oobs != Py_None && (PyTuple_CheckExact(oobs) || PyList_CheckExact(oobs))) {
        no = PySequence_Fast_GET_SIZE(oobs);
        obs_items = PySequence_Fast_ITEMS(oobs);
    } else {
        Py_RETURN_NONE;
    }
    if (have_tv && !read_xy(args[5], &tv)) Py_RETURN_NONE;
    if (have_ov && !read_xy(args[6], &ov)) Py_RETURN_NONE;
    if (!read_opt_complex(args[7], &last_h, &have_last) || !read_opt_complex(args[8], &ref, &have_ref))
        Py_RETURN_NONE;
    if (!PyFloat_CheckExact(args[9]) || !PyFloat_CheckExact(args[10])) Py_RETURN_NONE;
    const double last_yaw = PyFloat_AS_DOUBLE(args[9]), trim0 = PyFloat_AS_DOUBLE(args[10]);

    const Py_ssize_t p = P.particles, m_cap = 6 + np_ + no;
    Work W = {0};
    PyObject *result = NULL;
    int status = NOT_HANDLED;
    W.ids = malloc(sizeof(long long) * (np_ + 1));
    W.q = malloc(sizeof(cx) * (np_ + no + 1));
    W.bear = malloc(sizeof(double) * (np_ + 1));
    W.order = malloc(sizeof(Py_ssize_t) * (np_ + 1));
    W.cen = malloc(sizeof(double) * (5 * m_cap + 10 * p));
    if (!W.ids || !W.q || !W.bear || !W.order || !W.cen) {
        PyErr_NoMemory();
        status = FAILED;
        goto done;
    }
    W.d = W.cen + 2 * m_cap;
    W.wb = W.d + m_cap;
    W.wa = W.wb + m_cap;
    W.mem = W.wa + m_cap;
    {
        Py_ssize_t pos = 0, k = 0;
        PyObject *key, *val;
        while (PyDict_Next(opeers, &pos, &key, &val)) {
            if (!PyLong_CheckExact(key)) goto done;
            int overflow;
            long long id = PyLong_AsLongLongAndOverflow(key, &overflow);
            if (overflow || (id == -1 && PyErr_Occurred())) {
                PyErr_Clear();
                goto done;
            }
            if (id == P.vid || !read_xy(val, &W.q[k])) goto done;
            W.ids[k++] = id;
        }
        for (Py_ssize_t j = 0; j < no; j++)
            if (!read_xy(obs_items[j], &W.q[np_ + j])) goto done;
    }
    cx ff = {0.0, 0.0};
    if (have_tv && P.feedforward) ff = c_scale(tv, v[P_PERIOD]);

    /* plan(): the radial trim, the base on its leash */
    const double r = v[P_R], c = v[P_C], gamma = v[P_GAMMA], h_max = v[P_HMAX], two_pi = 2.0 * M_PI;
    double trim = trim0, a;
    if (v[P_LEASH] > 0 && v[P_TRIMG] > 0) {
        if (!c_abs(c_sub(own, tgt), &a)) goto done;
        double e = a - r;
        if (fabs(e) < 0.2) {
            double t = trim0 + v[P_TRIMG] * e;
            t = t > -0.2 ? t : -0.2;
            trim = t < 0.2 ? t : 0.2;
        }
    }
    cx base = own;
    if (v[P_LEASH] > 0 && have_ref) {
        cx dd = c_sub(ref, own);
        double dist;
        if (!c_abs(dd, &dist)) goto done;
        base = dist <= v[P_LEASH] ? ref : c_add(own, c_scale(dd, v[P_LEASH] / dist));
    }

    /* _cost(): ring neighbours from the angular order around the target, ids breaking ties */
    const Py_ssize_t n = 1 + np_;
    cx rel = c_sub(own, tgt);
    double d_it_now;
    if (!c_abs(rel, &d_it_now)) goto done;
    const double slot_angle = py_atan2(rel.im, rel.re);
    Py_ssize_t ring[2], nring = 0; /* peer indices */
    double spacing = 0.0;
    if (n >= 2) {
        /* insertion sort on (bearing, id), as sorted() orders the tuples */
        Py_ssize_t *order = W.order;
        for (Py_ssize_t k = 0; k < np_; k++) {
            cx dq = c_sub(W.q[k], tgt);
            W.bear[k] = py_atan2(dq.im, dq.re);
        }
        for (Py_ssize_t k = 0; k < n; k++) {
            Py_ssize_t cur = k < np_ ? k : -1;
            double ca = cur < 0 ? slot_angle : W.bear[cur];
            long long ci = cur < 0 ? P.vid : W.ids[cur];
            Py_ssize_t j = k;
            while (j > 0) {
                Py_ssize_t o = order[j - 1];
                double oa = o < 0 ? slot_angle : W.bear[o];
                long long oi = o < 0 ? P.vid : W.ids[o];
                if (!(ca == oa ? ci < oi : ca < oa)) break;
                order[j] = o;
                j--;
            }
            order[j] = cur;
        }
        Py_ssize_t k = 0;
        while (order[k] >= 0) k++;
        Py_ssize_t prev = order[(k - 1 + n) % n], next = order[(k + 1) % n];
        ring[0] = prev;
        ring[1] = next;
        nring = prev == next ? 1 : 2;
        spacing = 2.0 * r * sin(M_PI / (double)n);
    }
    cx rel_b = c_sub(base, tgt);
    double d_b;
    if (!c_abs(rel_b, &d_b)) goto done;
    const double r_ref = r - trim;
    double slot_err = 0.0, gap_prev = 0.0, gap_next = 0.0, err;
    if (nring) {
        gap_prev = py_mod(slot_angle - W.bear[ring[0]], two_pi);
        gap_next = py_mod(W.bear[ring[nring - 1]] - slot_angle, two_pi);
        if (n == 2) gap_next = two_pi - gap_prev;
        slot_err = 0.5 * (gap_next - gap_prev);
    }
    if (P.chord) {
        err = fabs(d_it_now - r);
        for (Py_ssize_t k = 0; k < nring; k++) {
            if (!c_abs(c_sub(W.q[ring[k]], own), &a)) goto done;
            err += fabs(a - spacing);
        }
    } else {
        err = fabs(d_b - r_ref);
        if (nring) {
            const double gap_d = two_pi / (double)n;
            err += r * (fabs(gap_prev - gap_d) + fabs(gap_next - gap_d));
        }
    }
    double ex;
    if (!py_exp(-err, &ex)) goto done;
    double omega_i = v[P_OMEGA] * (r_ref / r) * ex;
    if (ff.re != 0.0 || ff.im != 0.0) {
        double aff;
        if (!c_abs(ff, &aff)) goto done;
        double cap = h_max - 1.5 * aff;
        cap = cap > 0.0 ? cap : 0.0;
        double ao = fabs(omega_i);
        omega_i = copysign(cap < ao ? cap : ao, omega_i);
    }
    const cx tangent = d_b > 1e-6 ? c_quot_real(c_prod((cx){0.0, 1.0}, rel_b), d_b) : (cx){0.0, 0.0};
    const cx eta = c_scale(tangent, omega_i);

    /* the rows: residual rows first, then plain distance rows */
    Py_ssize_t m = 0;
    double cst = 0.0;
    const cx shift = c_sub(eta, base), pt_next = c_add(tgt, ff);
#define ROW(z, dk, wbk, wak)                                                                                         \
    do {                                                                                                             \
        W.cen[2 * m] = (z).re;                                                                                       \
        W.cen[2 * m + 1] = (z).im;                                                                                   \
        W.d[m] = (dk);                                                                                               \
        W.wb[m] = (wbk);                                                                                             \
        W.wa[m] = (wak);                                                                                             \
        m++;                                                                                                         \
    } while (0)
    ROW(c_add(pt_next, shift), r_ref, v[P_RHO], 0.0);
    int have_slot = 0;
    cx slot = {0, 0};
    if (nring && P.chord) {
        for (Py_ssize_t k = 0; k < nring; k++) {
            cx q = W.q[ring[k]];
            if (!c_abs(c_sub(q, own), &a) || !py_exp((c - a) / gamma, &ex)) goto done;
            ROW(c_add(c_add(q, ff), shift), spacing, 1.0 + ex, 0.0);
        }
    } else if (nring) {
        double th_base = d_b > 1e-6 ? py_atan2(rel_b.im, rel_b.re) : slot_angle;
        double th_slot = th_base + v[P_SLOTG] * slot_err;
        if (!isfinite(th_slot)) goto done; /* math.cos would raise */
        slot = c_add(pt_next, c_scale((cx){cos(th_slot), sin(th_slot)}, r_ref));
        have_slot = 1;
    }
    {
        const double hinge0 = v[P_HINGE0], look = v[P_LOOK], reach0 = v[P_REACH0], box_reach = sqrt(2.0) * h_max;
        double far = reach0;
        if (have_ov) {
            if (!c_abs(ov, &a)) goto done;
            far = reach0 + look * a + 1e-6;
        }
        for (Py_ssize_t k = 0; k < np_ + no; k++) {
            cx q = W.q[k];
            double a_b;
            if (!c_abs(c_sub(q, base), &a_b)) goto done;
            if (a_b > far) continue;
            double towards = 0.0;
            if (have_ov) {
                cx to_q = c_sub(q, own);
                double dq;
                if (!c_abs(to_q, &dq)) goto done;
                if (dq > 1e-9) towards = (ov.re * to_q.re + ov.im * to_q.im) / dq;
            }
            double guard, reach;
            if (towards > 0.0) {
                guard = hinge0 + look * towards;
                reach = guard + box_reach + 1e-9;
            } else {
                guard = hinge0;
                reach = reach0;
            }
            if (a_b - reach > 0) continue;
            if (!c_abs(c_sub(q, own), &a)) goto done;
            double d_now = a_b < a ? a_b : a;
            if (!py_exp((c - d_now) / gamma, &ex)) goto done;
            double kappa = v[P_CW] * (1.0 + ex);
            ROW(c_sub(q, base), guard, 0.5 * kappa, -0.5 * kappa);
            cst += 0.5 * kappa * guard;
        }
    }
    if (P.disc) {
        ROW(((cx){0.0, 0.0}), h_max, 500.0, 500.0); /* 0.5 k_disc, k_disc = 1e3 */
        cst -= 500.0 * h_max;
    }
    const Py_ssize_t mb = m;
    if (have_slot) ROW(c_add(slot, shift), 0.0, 0.0, v[P_SPW]);
    ROW(eta, 0.0, 0.0, v[P_TIE]);
#undef ROW

    if (rows_only) {
        PyObject *lc = PyList_New(m), *ld = PyList_New(mb), *lwb = PyList_New(mb), *lwa = PyList_New(m);
        PyObject *lring = PyTuple_New(nring);
        if (lc && ld && lwb && lwa && lring) {
            for (Py_ssize_t k = 0; k < m; k++) {
                PyList_SET_ITEM(lc, k, PyComplex_FromDoubles(W.cen[2 * k], W.cen[2 * k + 1]));
                PyList_SET_ITEM(lwa, k, PyFloat_FromDouble(W.wa[k]));
            }
            for (Py_ssize_t k = 0; k < mb; k++) {
                PyList_SET_ITEM(ld, k, PyFloat_FromDouble(W.d[k]));
                PyList_SET_ITEM(lwb, k, PyFloat_FromDouble(W.wb[k]));
            }
            for (Py_ssize_t k = 0; k < nring; k++) PyTuple_SET_ITEM(lring, k, PyLong_FromLongLong(W.ids[ring[k]]));
            result = Py_BuildValue("(NNNNd(NddNdnNNNN)d)", lc, ld, lwb, lwa, cst, complex_of(eta), omega_i,
                                   slot_angle, lring, spacing, n, complex_of(pt_next), complex_of(ff),
                                   complex_of(own), complex_of(base), trim);
        } else {
            Py_XDECREF(lc);
            Py_XDECREF(ld);
            Py_XDECREF(lwb);
            Py_XDECREF(lwa);
            Py_XDECREF(lring);
        }
        status = result ? 0 : FAILED;
        goto done;
    }

    /* plan(): the warm start, the PSO (the key drawn only now: nothing above changed a thing) */
    double sd[6];
    Py_ssize_t ns = 0;
    if (have_last) {
        sd[2 * ns] = last_h.re;
        sd[2 * ns + 1] = last_h.im;
        ns++;
    }
    cx s1 = c_add(eta, ff);
    sd[2 * ns] = s1.re;
    sd[2 * ns + 1] = s1.im;
    ns++;
    sd[2 * ns] = 0.0;
    sd[2 * ns + 1] = 0.0;
    ns++;
    if (ns > p) ns = p;
    PyObject *okey = PyObject_CallNoArgs(oraw);
    if (!okey) {
        status = FAILED;
        goto done;
    }
    unsigned long long key = PyLong_AsUnsignedLongLong(okey);
    Py_DECREF(okey);
    if (key == (unsigned long long)-1 && PyErr_Occurred()) {
        status = FAILED;
        goto done;
    }
    status = 0; /* handled from here on: the RNG has moved */
    cx h;
    double best;
    Py_BEGIN_ALLOW_THREADS
    best = pso_run(W.cen, W.d, W.wb, W.wa, m, mb, key, sd, ns, h_max, p, P.iterations, v[P_W], v[P_C1], v[P_C2],
                   W.mem, &h.re, &h.im);
    Py_END_ALLOW_THREADS
    double value = best + cst;
    double ah = 0.0;
    if (P.disc && (c_abs(h, &ah), ah > h_max)) {
        h = c_scale(h, h_max / ah);
        /* DistanceCost.value_at: the rows in order, distances as abs(complex) */
        double f = 0.0;
        for (Py_ssize_t k = 0; k < m; k++) {
            double dist;
            c_abs(c_sub((cx){W.cen[2 * k], W.cen[2 * k + 1]}, h), &dist);
            if (k < mb) f = (f + W.wa[k] * dist) + W.wb[k] * fabs(dist - W.d[k]);
            else f += W.wa[k] * dist;
        }
        value = f + cst;
    }
    const cx pd = c_add(base, h);
    /* target_yaw_rad: the bearing of the target from p_d, the last yaw within 1 cm */
    double yaw, dx = pt_next.re - pd.re, dy = pt_next.im - pd.im, hyp = hypot(dx, dy);
    if (fabs(hyp - 1e-2) < 1e-15) {
        /* at the bound math.hypot (CPython's own, not libm's) decides */
        PyObject *ph = PyObject_CallFunction(math_hypot, "dd", dx, dy);
        if (!ph) {
            status = FAILED;
            goto done;
        }
        hyp = PyFloat_AsDouble(ph);
        Py_DECREF(ph);
    }
    yaw = hyp < 1e-2 ? last_yaw : py_atan2(dy, dx);
    const double period = v[P_PERIOD];
    PyObject *out = PyList_New(10), *lring = PyTuple_New(nring);
    if (!out || !lring) {
        Py_XDECREF(out);
        Py_XDECREF(lring);
        status = FAILED;
        goto done;
    }
    const double outv[10] = {pd.re, pd.im, v[P_ALT], h.re / period, h.im / period, 0.0, h.re, h.im, eta.re, eta.im};
    for (int k = 0; k < 10; k++) PyList_SET_ITEM(out, k, PyFloat_FromDouble(outv[k]));
    for (Py_ssize_t k = 0; k < nring; k++) PyTuple_SET_ITEM(lring, k, PyLong_FromLongLong(W.ids[ring[k]]));
    result = Py_BuildValue("(NdNddNddnNd)", complex_of(h), value, complex_of(pd), yaw, trim, out, omega_i, slot_angle,
                           n, lring, spacing);
    if (!result) status = FAILED;

done:
    free(W.ids);
    free(W.q);
    free(W.bear);
    free(W.order);
    free(W.cen);
    if (status == NOT_HANDLED) Py_RETURN_NONE;
    return result;
}

static PyMethodDef methods[] = {
    {"minimize", minimize, METH_VARARGS, "PSO over the structured distance cost (see pso.py)."},
    {"params", params, METH_VARARGS, "The planner's constants for plan_step, as bytes."},
    {"plan_step", (PyCFunction)(void (*)(void))plan_step, METH_FASTCALL, "One SurroundPlanner.plan step."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pso_c", "Compiled planner step for flightd.", -1,
                                    methods};

PyMODINIT_FUNC PyInit__pso_c(void) {
    PyObject *math = PyImport_ImportModule("math");
    if (!math) return NULL;
    math_hypot = PyObject_GetAttrString(math, "hypot");
    Py_DECREF(math);
    if (!math_hypot) return NULL;
    PyObject *mod = PyModule_Create(&module);
    /* pso.py uses only a kernel of its own API (a stale build of an older source is skipped) */
    if (mod && PyModule_AddIntConstant(mod, "API", 3) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
