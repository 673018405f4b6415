/*
 * Compiled 1 kHz inner step of the lockstep simulator (optional extension; sim/lockstep.py).
 * Runs in the caller's thread, with the GIL released while it computes.
 *
 * The same arithmetic as the scalar reference, in the same order: the paper's eq. 16 attitude
 * controller (flightd.control.attitude.AttitudeController.torque_floats, with the bounded function
 * of flightd.control.bounded.sigma_cyl_xyz) and the RK4 step of eq. 1 with thrust and torque
 * saturation and ground contact (sim.dynamics.rk4_inplace), for n vehicles over a number of
 * physics steps with the references, thrusts and external forces held. A Python loop over those
 * costs more than the arithmetic; this one does not. No NumPy headers: arrays arrive through the
 * buffer protocol.
 *
 * eq16_rk4(x, q_d, thrust, ext, consts, steps, dt, tau)
 *   x:      float64 (n, 13) state per vehicle [p (3) ENU m, v (3) ENU m/s, q (4) FLU->ENU, Omega (3)
 *           body rad/s], changed in place
 *   q_d:    float64 (n, 4) desired attitudes     thrust: float64 (n,) collective thrust [N]
 *   ext:    float64 (n, 3) external force [N, ENU]
 *   consts: float64 (CONSTS,) see the C_* indices below (airframe, gains, ground height)
 *   tau:    float64 (n, 3) written: the torque of the last step (eq. 16 before saturation) [N m]
 * The module's API constant names this signature.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

enum {
    C_MASS, C_G, C_TMAX, C_TAUX, C_TAUY, C_TAUZ, C_JX, C_JY, C_JZ,
    C_KRKC0, C_KRKC1, C_KRKC2, C_KC0, C_KC1, C_KC2, C_KD0, C_KD1, C_KD2,
    C_JKR0, C_JKR1, C_JKR2, C_DXY, C_DZ, C_CXY, C_CZ, C_GROUND, CONSTS
};

static int get_buf(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *what) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->itemsize != 8 || (view->format && strcmp(view->format, "d") != 0)) {
        PyErr_Format(PyExc_TypeError, "%s must be a contiguous float64 buffer", what);
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len / 8 != n) {
        PyErr_Format(PyExc_ValueError, "%s has %zd values, expected %zd", what, view->len / 8, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static inline double fmin_py(double a, double b) { return b < a ? b : a; } /* Python's min(a, b) */
static inline double fmax_py(double a, double b) { return b > a ? b : a; } /* Python's max(a, b) */

/* sigma_cyl_xyz of flightd/control/bounded.py, in place */
static void sigma_cyl(double *x, double *y, double *z, double bxy, double bz) {
    double n = hypot(*x, *y);
    if (n > bxy) {
        if (isinf(n)) {
            double dx = *x, dy = *y;
            if (isnan(dx) || isnan(dy)) {
                dx = dy = NAN;
            } else if (isinf(dx) || isinf(dy)) {
                dx = isinf(dx) ? copysign(1.0, dx) : 0.0;
                dy = isinf(dy) ? copysign(1.0, dy) : 0.0;
            } else {
                double m = fmax_py(fabs(dx), fabs(dy));
                dx /= m;
                dy /= m;
            }
            double dn = hypot(dx, dy);
            *x = dx / dn;
            *y = dy / dn;
            n = 1.0;
        }
        double s = bxy / n;
        *x *= s;
        *y *= s;
    } else if (n != n) {
        *x = *y = NAN;
    }
    if (*z > bz)
        *z = bz;
    else if (*z < -bz)
        *z = -bz;
}

/* AttitudeController.torque_floats */
static void torque(const double *k, const double *q, const double *w, const double *qd, double *tau) {
    double a0 = qd[0], a1 = qd[1], a2 = qd[2], a3 = qd[3];
    double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3];
    double e0 = a0 * q0 + a1 * q1 + a2 * q2 + a3 * q3;
    double e1 = a0 * q1 - a1 * q0 - a2 * q3 + a3 * q2;
    double e2 = a0 * q2 + a1 * q3 - a2 * q0 - a3 * q1;
    double e3 = a0 * q3 - a1 * q2 + a2 * q1 - a3 * q0;
    if (e0 < 0.0) {
        e0 = -e0;
        e1 = -e1;
        e2 = -e2;
        e3 = -e3;
    }
    double ww = fmin_py(1.0, fmax_py(-1.0, e0));
    double s = sqrt(e1 * e1 + e2 * e2 + e3 * e3);
    double ratio;
    if (s < 1e-12)
        ratio = ww > 0.5 ? 2.0 / ww : 0.0;
    else
        ratio = 2.0 * atan2(s, ww) / s;
    double wx = w[0], wy = w[1], wz = w[2];
    double ix = wx + k[C_KRKC0] * e1 * ratio, iy = wy + k[C_KRKC1] * e2 * ratio, iz = wz + k[C_KRKC2] * e3 * ratio;
    sigma_cyl(&ix, &iy, &iz, k[C_DXY], k[C_DZ]);
    double ox = k[C_KC0] * wx + k[C_KD0] * ix, oy = k[C_KC1] * wy + k[C_KD1] * iy, oz = k[C_KC2] * wz + k[C_KD2] * iz;
    sigma_cyl(&ox, &oy, &oz, k[C_CXY], k[C_CZ]);
    double jx = k[C_JX], jy = k[C_JY], jz = k[C_JZ];
    tau[0] = wy * jz * wz - wz * jy * wy - k[C_JKR0] * ox;
    tau[1] = wz * jx * wx - wx * jz * wz - k[C_JKR1] * oy;
    tau[2] = wx * jy * wy - wy * jx * wx - k[C_JKR2] * oz;
}

/* sim.dynamics.rk4_inplace without its return values (touchdown speed: not used in lockstep) */
static void rk4(const double *k, double *s, double thrust, const double *tau, double dt, const double *ext) {
    double t = fmin_py(fmax_py(thrust, 0.0), k[C_TMAX]);
    double mx = k[C_TAUX], my = k[C_TAUY], mz = k[C_TAUZ];
    double tx = fmin_py(fmax_py(tau[0], -mx), mx);
    double ty = fmin_py(fmax_py(tau[1], -my), my);
    double tz = fmin_py(fmax_py(tau[2], -mz), mz);
    double m = k[C_MASS];
    double a = t / m;
    double fx = ext[0] / m, fy = ext[1] / m, fz = ext[2] / m - k[C_G];
    double jx = k[C_JX], jy = k[C_JY], jz = k[C_JZ];
    double ground = k[C_GROUND];
    double p0 = s[0], p1 = s[1], p2 = s[2], v0 = s[3], v1 = s[4], v2 = s[5];
    double q0 = s[6], q1 = s[7], q2 = s[8], q3 = s[9], w0 = s[10], w1 = s[11], w2 = s[12];
    double h = 0.5 * dt;
    double jzy = jz - jy, jxz = jx - jz, jyx = jy - jx;
    /* k1 */
    double a1 = a * (2.0 * q0 * q2 + 2.0 * q1 * q3) + fx;
    double a2 = a * (2.0 * q2 * q3 - 2.0 * q0 * q1) + fy;
    double a3 = a * (1.0 - 2.0 * (q1 * q1 + q2 * q2)) + fz;
    double g0 = 0.5 * (-q1 * w0 - q2 * w1 - q3 * w2);
    double g1 = 0.5 * (q0 * w0 + q2 * w2 - q3 * w1);
    double g2 = 0.5 * (q0 * w1 - q1 * w2 + q3 * w0);
    double g3 = 0.5 * (q0 * w2 + q1 * w1 - q2 * w0);
    double o0 = (tx - jzy * w1 * w2) / jx;
    double o1 = (ty - jxz * w2 * w0) / jy;
    double o2 = (tz - jyx * w0 * w1) / jz;
    /* k2 */
    double b0 = v0 + h * a1, b1 = v1 + h * a2, b2 = v2 + h * a3;
    double r0 = q0 + h * g0, r1 = q1 + h * g1, r2 = q2 + h * g2, r3 = q3 + h * g3;
    double u0 = w0 + h * o0, u1 = w1 + h * o1, u2 = w2 + h * o2;
    double c1 = a * (2.0 * r0 * r2 + 2.0 * r1 * r3) + fx;
    double c2 = a * (2.0 * r2 * r3 - 2.0 * r0 * r1) + fy;
    double c3 = a * (1.0 - 2.0 * (r1 * r1 + r2 * r2)) + fz;
    double h0 = 0.5 * (-r1 * u0 - r2 * u1 - r3 * u2);
    double h1 = 0.5 * (r0 * u0 + r2 * u2 - r3 * u1);
    double h2 = 0.5 * (r0 * u1 - r1 * u2 + r3 * u0);
    double h3 = 0.5 * (r0 * u2 + r1 * u1 - r2 * u0);
    double m0 = (tx - jzy * u1 * u2) / jx;
    double m1 = (ty - jxz * u2 * u0) / jy;
    double m2 = (tz - jyx * u0 * u1) / jz;
    /* k3 */
    double d0 = v0 + h * c1, d1 = v1 + h * c2, d2 = v2 + h * c3;
    r0 = q0 + h * h0, r1 = q1 + h * h1, r2 = q2 + h * h2, r3 = q3 + h * h3;
    u0 = w0 + h * m0, u1 = w1 + h * m1, u2 = w2 + h * m2;
    double e1 = a * (2.0 * r0 * r2 + 2.0 * r1 * r3) + fx;
    double e2 = a * (2.0 * r2 * r3 - 2.0 * r0 * r1) + fy;
    double e3 = a * (1.0 - 2.0 * (r1 * r1 + r2 * r2)) + fz;
    double i0 = 0.5 * (-r1 * u0 - r2 * u1 - r3 * u2);
    double i1 = 0.5 * (r0 * u0 + r2 * u2 - r3 * u1);
    double i2 = 0.5 * (r0 * u1 - r1 * u2 + r3 * u0);
    double i3 = 0.5 * (r0 * u2 + r1 * u1 - r2 * u0);
    double n0 = (tx - jzy * u1 * u2) / jx;
    double n1 = (ty - jxz * u2 * u0) / jy;
    double n2 = (tz - jyx * u0 * u1) / jz;
    /* k4 */
    double f0 = v0 + dt * e1, f1 = v1 + dt * e2, f2 = v2 + dt * e3;
    r0 = q0 + dt * i0, r1 = q1 + dt * i1, r2 = q2 + dt * i2, r3 = q3 + dt * i3;
    u0 = w0 + dt * n0, u1 = w1 + dt * n1, u2 = w2 + dt * n2;
    double k1x = a * (2.0 * r0 * r2 + 2.0 * r1 * r3) + fx;
    double k1y = a * (2.0 * r2 * r3 - 2.0 * r0 * r1) + fy;
    double k1z = a * (1.0 - 2.0 * (r1 * r1 + r2 * r2)) + fz;
    double l0 = 0.5 * (-r1 * u0 - r2 * u1 - r3 * u2);
    double l1 = 0.5 * (r0 * u0 + r2 * u2 - r3 * u1);
    double l2 = 0.5 * (r0 * u1 - r1 * u2 + r3 * u0);
    double l3 = 0.5 * (r0 * u2 + r1 * u1 - r2 * u0);
    double z0 = (tx - jzy * u1 * u2) / jx;
    double z1 = (ty - jxz * u2 * u0) / jy;
    double z2 = (tz - jyx * u0 * u1) / jz;
    double c = dt / 6.0;
    p0 += c * (v0 + 2.0 * b0 + 2.0 * d0 + f0);
    p1 += c * (v1 + 2.0 * b1 + 2.0 * d1 + f1);
    p2 += c * (v2 + 2.0 * b2 + 2.0 * d2 + f2);
    v0 += c * (a1 + 2.0 * c1 + 2.0 * e1 + k1x);
    v1 += c * (a2 + 2.0 * c2 + 2.0 * e2 + k1y);
    v2 += c * (a3 + 2.0 * c3 + 2.0 * e3 + k1z);
    q0 += c * (g0 + 2.0 * h0 + 2.0 * i0 + l0);
    q1 += c * (g1 + 2.0 * h1 + 2.0 * i1 + l1);
    q2 += c * (g2 + 2.0 * h2 + 2.0 * i2 + l2);
    q3 += c * (g3 + 2.0 * h3 + 2.0 * i3 + l3);
    w0 += c * (o0 + 2.0 * m0 + 2.0 * n0 + z0);
    w1 += c * (o1 + 2.0 * m1 + 2.0 * n1 + z1);
    w2 += c * (o2 + 2.0 * m2 + 2.0 * n2 + z2);
    double qn = sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3);
    s[0] = p0, s[1] = p1, s[2] = p2, s[3] = v0, s[4] = v1, s[5] = v2;
    s[6] = q0 / qn, s[7] = q1 / qn, s[8] = q2 / qn, s[9] = q3 / qn;
    s[10] = w0, s[11] = w1, s[12] = w2;
    if (s[2] > ground) return;
    s[2] = ground;
    s[3] = s[4] = s[5] = 0.0;
    s[10] = s[11] = s[12] = 0.0;
}

static PyObject *eq16_rk4(PyObject *self, PyObject *args) {
    PyObject *ox, *oq, *ot, *oe, *ok, *otau;
    Py_ssize_t steps;
    double dt;
    if (!PyArg_ParseTuple(args, "OOOOOndO", &ox, &oq, &ot, &oe, &ok, &steps, &dt, &otau)) return NULL;
    Py_buffer bt;
    if (PyObject_GetBuffer(ot, &bt, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    Py_ssize_t n = bt.len / 8;
    PyBuffer_Release(&bt);
    if (n < 1 || steps < 0) return PyErr_Format(PyExc_ValueError, "need >= 1 vehicle and >= 0 steps");
    Py_buffer bx, bq, be, bk, btau;
    if (get_buf(ox, &bx, 13 * n, 1, "x") < 0) return NULL;
    if (get_buf(oq, &bq, 4 * n, 0, "q_d") < 0) goto f_x;
    if (get_buf(ot, &bt, n, 0, "thrust") < 0) goto f_q;
    if (get_buf(oe, &be, 3 * n, 0, "ext") < 0) goto f_t;
    if (get_buf(ok, &bk, CONSTS, 0, "consts") < 0) goto f_e;
    if (get_buf(otau, &btau, 3 * n, 1, "tau") < 0) goto f_k;
    double *x = bx.buf, *tau = btau.buf;
    const double *qd = bq.buf, *th = bt.buf, *ext = be.buf, *k = bk.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t step = 0; step < steps; step++) {
        for (Py_ssize_t i = 0; i < n; i++) {
            double *s = x + 13 * i;
            torque(k, s + 6, s + 10, qd + 4 * i, tau + 3 * i);
            rk4(k, s, th[i], tau + 3 * i, dt, ext + 3 * i);
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&btau);
    PyBuffer_Release(&bk);
    PyBuffer_Release(&be);
    PyBuffer_Release(&bt);
    PyBuffer_Release(&bq);
    PyBuffer_Release(&bx);
    Py_RETURN_NONE;
f_k:
    PyBuffer_Release(&bk);
f_e:
    PyBuffer_Release(&be);
f_t:
    PyBuffer_Release(&bt);
f_q:
    PyBuffer_Release(&bq);
f_x:
    PyBuffer_Release(&bx);
    return NULL;
}

static PyMethodDef methods[] = {
    {"eq16_rk4", eq16_rk4, METH_VARARGS, "Eq. 16 then RK4 of eq. 1 for n vehicles over steps (see sim/lockstep.py)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_inner_c", "Compiled lockstep inner step.", -1, methods};

PyMODINIT_FUNC PyInit__inner_c(void) {
    PyObject *mod = PyModule_Create(&module);
    if (mod && (PyModule_AddIntConstant(mod, "API", 1) < 0 || PyModule_AddIntConstant(mod, "CONSTS", CONSTS) < 0)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
