/*
 * Compiled inner loop of flightd.planning.pso.SwarmSolver.minimize (optional extension).
 *
 * The same global-best PSO and the same structured cost as the NumPy code in pso.py, written as
 * plain loops: at 40 particles x 30 iterations NumPy spends its time in per-call overhead, not in
 * arithmetic. The random factors are drawn by the caller's numpy Generator and passed in, so both
 * implementations consume the RNG identically; results agree to rounding (sums are accumulated in
 * a different order than NumPy's dot). No NumPy headers: arrays arrive through the buffer protocol.
 *
 * minimize(centres, d, wb, wa, rand, seeds, h_max, particles, iterations, inertia, c1, c2)
 *   centres: float64 (m, 2)  [east, north] per row         d, wb: float64 (mb,)   wa: float64 (m,)
 *   rand:    float64 ((2*it + 2) * 2p): r1 (it, 2p), r2 (it, 2p), u_x (2p), u_v (2p)
 *   seeds:   float64 (s, 2) warm-start particles (s <= p)
 * returns (h_east, h_north, cost_without_const)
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

static inline double clampd(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

static inline double cost_at(double x, double y, const double *c, const double *d, const double *wb,
                             const double *wa, Py_ssize_t m, Py_ssize_t mb) {
    double s = 0.0;
    for (Py_ssize_t k = 0; k < m; k++) {
        double dx = c[2 * k] - x, dy = c[2 * k + 1] - y;
        double dist = sqrt(dx * dx + dy * dy); /* not hypot: slower, and metres never overflow */
        s += wa[k] * dist;
        if (k < mb) s += wb[k] * fabs(dist - d[k]);
    }
    return s;
}

static PyObject *minimize(PyObject *self, PyObject *args) {
    PyObject *oc, *od, *owb, *owa, *orand, *oseeds;
    double h, w, c1, c2;
    Py_ssize_t p, it;
    if (!PyArg_ParseTuple(args, "OOOOOOdnnddd", &oc, &od, &owb, &owa, &orand, &oseeds, &h, &p, &it, &w, &c1,
                          &c2))
        return NULL;
    if (p < 2 || it < 1) return PyErr_Format(PyExc_ValueError, "need >= 2 particles and >= 1 iteration");
    Py_buffer bc, bd, bwb, bwa, br, bs;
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
    if (get_buf(orand, &br, (2 * it + 2) * 2 * p, "rand") < 0) goto fail_wa;
    if (get_buf(oseeds, &bs, -1, "seeds") < 0) goto fail_r;

    const double *c = bc.buf, *d = bd.buf, *wb = bwb.buf, *wa = bwa.buf, *rnd = br.buf, *sd = bs.buf;
    Py_ssize_t ns = bs.len / 16, tp = 2 * p;
    double *mem = malloc(sizeof(double) * (3 * tp + p));
    if (!mem) {
        PyErr_NoMemory();
        goto fail_s;
    }
    double *xa = mem, *xb = mem + tp, *pb = mem + 2 * tp, *pbc = mem + 3 * tp; /* pbc: p costs */
    const double *r1 = rnd, *r2 = rnd + it * tp, *ux = rnd + 2 * it * tp, *uv = rnd + (2 * it + 1) * tp;
    double gx, gy, gcost;

    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; j < tp; j++) {
        xa[j] = ux[j] * (2.0 * h) - h;
        xb[j] = (uv[j] - 0.5) * -h + xa[j];
    }
    for (Py_ssize_t i = 0; i < ns && i < p; i++) {
        double zx = clampd(sd[2 * i], -h, h), zy = clampd(sd[2 * i + 1], -h, h);
        xa[2 * i] = xb[2 * i] = zx;
        xa[2 * i + 1] = xb[2 * i + 1] = zy;
    }
    Py_ssize_t gi = 0;
    for (Py_ssize_t i = 0; i < p; i++) {
        pb[2 * i] = xa[2 * i];
        pb[2 * i + 1] = xa[2 * i + 1];
        pbc[i] = cost_at(xa[2 * i], xa[2 * i + 1], c, d, wb, wa, m, mb);
        if (pbc[i] < pbc[gi]) gi = i;
    }
    gcost = pbc[gi];
    gx = pb[2 * gi];
    gy = pb[2 * gi + 1];
    for (Py_ssize_t k = 0; k < it; k++) {
        /* even k: x_a is current, the new x goes into x_b; odd k: the other way round */
        double *xn = (k & 1) ? xa : xb;
        const double *ra = r1 + k * tp, *rb = r2 + k * tp;
        for (Py_ssize_t j = 0; j < tp; j++) {
            double k2 = ra[j] * c1, k3 = rb[j] * c2, phi = (1.0 + w) - (k2 + k3);
            double ka = (k & 1) ? -w : phi, kb = (k & 1) ? phi : -w;
            double g = (j & 1) ? gy : gx;
            xn[j] = clampd((ka * xa[j] + k2 * pb[j]) + (kb * xb[j] + k3 * g), -h, h);
        }
        Py_ssize_t bi = -1;
        for (Py_ssize_t i = 0; i < p; i++) {
            double f = cost_at(xn[2 * i], xn[2 * i + 1], c, d, wb, wa, m, mb);
            if (f < pbc[i]) {
                pbc[i] = f;
                pb[2 * i] = xn[2 * i];
                pb[2 * i + 1] = xn[2 * i + 1];
            }
            if (bi < 0 || pbc[i] < pbc[bi]) bi = i;
        }
        if (pbc[bi] < gcost) {
            gcost = pbc[bi];
            gx = pb[2 * bi];
            gy = pb[2 * bi + 1];
        }
    }
    Py_END_ALLOW_THREADS
    free(mem);
    PyBuffer_Release(&bs);
    PyBuffer_Release(&br);
    PyBuffer_Release(&bwa);
    PyBuffer_Release(&bwb);
    PyBuffer_Release(&bd);
    PyBuffer_Release(&bc);
    return Py_BuildValue("ddd", gx, gy, gcost);

fail_s:
    PyBuffer_Release(&bs);
fail_r:
    PyBuffer_Release(&br);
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

PyMODINIT_FUNC PyInit__pso_c(void) { return PyModule_Create(&module); }
