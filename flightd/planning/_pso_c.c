/*
 * Compiled inner loop of flightd.planning.pso.SwarmSolver.minimize (optional extension).
 *
 * The same global-best PSO and the same structured cost as the NumPy code in pso.py, written as
 * plain loops: at 40 particles x 30 iterations NumPy spends its time in per-call overhead, not in
 * arithmetic. The random factors come from the counter-based stream of pso.py (:func:`stream`:
 * factors 2i and 2i + 1 are the high and low 32-bit halves of splitmix64(key + (i + 1) * golden
 * gamma), times 2^-32), computed here as they are used; the NumPy kernel computes the same values
 * as an array, so both consume the caller's Generator identically (one 64-bit key per call) and
 * agree to rounding (sums are accumulated in a different order than NumPy's dot). Particles are
 * stored as separate east and north arrays, so the cost loop over particles vectorises. No NumPy
 * headers: arrays arrive through the buffer protocol.
 *
 * minimize(centres, d, wb, wa, key, seeds, h_max, particles, iterations, inertia, c1, c2)
 *   centres: float64 (m, 2)  [east, north] per row         d, wb: float64 (mb,)   wa: float64 (m,)
 *   key:     unsigned 64-bit int; the stream holds r1 (it, 2p), r2 (it, 2p), u_x (2p), u_v (2p)
 *   seeds:   sequence of complex (east + 1j north) warm-start particles (the first p are used)
 * returns (h as complex, cost_without_const)
 * The module's API constant (2) names this signature and stream.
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

static PyObject *minimize(PyObject *self, PyObject *args) {
    PyObject *oc, *od, *owb, *owa, *oseeds;
    unsigned long long key;
    double h, w, c1, c2;
    Py_ssize_t p, it;
    if (!PyArg_ParseTuple(args, "OOOOKOdnnddd", &oc, &od, &owb, &owa, &key, &oseeds, &h, &p, &it, &w, &c1, &c2))
        return NULL;
    if (p < 2 || it < 1) return PyErr_Format(PyExc_ValueError, "need >= 2 particles and >= 1 iteration");
    Py_buffer bc, bd, bwb, bwa;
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

    const double *c = bc.buf, *d = bd.buf, *wb = bwb.buf, *wa = bwa.buf;
    double *mem = malloc(sizeof(double) * 10 * p);
    if (!mem) {
        PyErr_NoMemory();
        goto fail_wa;
    }
    /* rows A and B (x_a, x_b of pso.py: current and previous, roles alternate), personal bests,
     * costs, the warm-start particles */
    double *ax = mem, *ay = mem + p, *bx = mem + 2 * p, *by = mem + 3 * p, *px = mem + 4 * p, *py = mem + 5 * p;
    double *pbc = mem + 6 * p, *f = mem + 7 * p, *sd = mem + 8 * p;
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
    /* word offsets of r1 (it, p), r2 (it, p), u_x (p), u_v (p) in the stream */
    const unsigned long long w1 = 0, w2 = (unsigned long long)(it * p), wx = 2ULL * it * p, wv = wx + p;
    double gx, gy, gcost;

    Py_BEGIN_ALLOW_THREADS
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
    Py_END_ALLOW_THREADS
    free(mem);
    PyBuffer_Release(&bwa);
    PyBuffer_Release(&bwb);
    PyBuffer_Release(&bd);
    PyBuffer_Release(&bc);
    Py_complex hz = {gx, gy};
    return Py_BuildValue("Dd", &hz, gcost);

fail_mem:
    free(mem);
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

static PyMethodDef methods[] = {
    {"minimize", minimize, METH_VARARGS, "PSO over the structured distance cost (see pso.py)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pso_c", "Compiled PSO kernel for flightd.", -1,
                                    methods};

PyMODINIT_FUNC PyInit__pso_c(void) {
    PyObject *mod = PyModule_Create(&module);
    /* pso.py uses only a kernel of its own API (a stale build of an older source is skipped) */
    if (mod && PyModule_AddIntConstant(mod, "API", 2) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
