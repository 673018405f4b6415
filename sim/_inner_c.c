/*
 * Compiled physics-rate inner step of the lockstep simulator (optional extension; sim/lockstep.py)
 * and of the real-time simulator's vehicles (plant_step; sim/plant.py CompiledPlant). Runs in the
 * caller's thread; the multi-step calls release the GIL while they compute.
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
 *
 * px4_plant(x, q_d, thrust_norm, ext, consts, steps, dt, tau)
 *   PX4's own inner loop (sim/inner/px4.py), the mixer, the motors and the rotor drag
 *   (sim/actuators.py) and the RK4 step, as sim/plant.py InnerLoopPlant.step is called by
 *   sim.vehicle.SimVehicle (external force not felt on the ground). x: float64 (n, PX4_STATE),
 *   the 13 rigid-body values then the S_* plant states below; thrust_norm (n,) 0..1; consts
 *   (PX4_CONSTS,) the P_* values below; tau (n, 3) written: the motors' torque [N m, FLU].
 *
 * ardupilot_plant(x, q_d, thrust_norm, ext, consts, steps, dt, tau)
 *   The same with ArduCopter's own inner loop (sim/inner/ardupilot.py) and ArduPilot's mixer
 *   factors. x: float64 (n, AP_STATE), the 13 rigid-body values then the R_* states below;
 *   consts (AP_CONSTS,) the A_* values below.
 * plant_step(flavour, x, q_d, thrust_norm, ext, consts, dt, on_ground, out)
 *   One step of one vehicle as sim.vehicle.SimVehicle steps its sim.plant.InnerLoopPlant:
 *   flavour FLAVOUR_PX4 or FLAVOUR_AP; x float64 (PX4_STATE,) or (AP_STATE,), one row of the
 *   layouts above, changed in place; q_d float64 (4,) or None (motors off: the inner loop stops,
 *   the motors spin down); thrust_norm 0..1; ext float64 (3,) [N, ENU], not felt on_ground (the
 *   contact after the previous step); consts as above; out float64 (7,) written: on_ground,
 *   touchdown, touchdown speed [m/s], collective thrust [N], torque (3) [N m, FLU].
 * The module's API constant names these signatures; PX4_GROUND / AP_GROUND are the columns of x
 * that say "on the ground after the last step", PX4_INT / AP_INT the rate integrators',
 * PX4_MOTORS / AP_MOTORS the motors' thrust fractions.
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

/* sim.dynamics.rk4_inplace; returns on_ground. touch (NULL in lockstep, which does not read it):
 * written {touchdown, touchdown speed [m/s]} */
static int rk4(const double *k, double *s, double thrust, const double *tau, double dt, const double *ext,
               double ground, double *touch) {
    double t = fmin_py(fmax_py(thrust, 0.0), k[C_TMAX]);
    double mx = k[C_TAUX], my = k[C_TAUY], mz = k[C_TAUZ];
    double tx = fmin_py(fmax_py(tau[0], -mx), mx);
    double ty = fmin_py(fmax_py(tau[1], -my), my);
    double tz = fmin_py(fmax_py(tau[2], -mz), mz);
    double m = k[C_MASS];
    double a = t / m;
    double fx = ext[0] / m, fy = ext[1] / m, fz = ext[2] / m - k[C_G];
    double jx = k[C_JX], jy = k[C_JY], jz = k[C_JZ];
    double p0 = s[0], p1 = s[1], p2 = s[2], v0 = s[3], v1 = s[4], v2 = s[5];
    double q0 = s[6], q1 = s[7], q2 = s[8], q3 = s[9], w0 = s[10], w1 = s[11], w2 = s[12];
    int before = p2 <= ground + 1e-9;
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
    if (touch) touch[0] = touch[1] = 0.0;
    if (s[2] > ground) return 0;
    if (touch && !before) {
        touch[0] = 1.0;
        touch[1] = fmax_py(0.0, -s[5]);
    }
    s[2] = ground;
    s[3] = s[4] = s[5] = 0.0;
    s[10] = s[11] = s[12] = 0.0;
    return 1;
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
            rk4(k, s, th[i], tau + 3 * i, dt, ext + 3 * i, k[C_GROUND], NULL);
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

/* ---- PX4's own inner loop, mixer, motors and drag: sim/inner/px4.py (Px4InnerLoop),
 * sim/actuators.py and sim/plant.py (InnerLoopPlant.step as sim.vehicle.SimVehicle calls it),
 * the same arithmetic in the same order. The first 9 constants are laid out as C_MASS..C_JZ,
 * so rk4() reads them from either table. */

enum {
    P_MASS, P_G, P_TMAX, P_TAUX, P_TAUY, P_TAUZ, P_JX, P_JY, P_JZ, P_DRAG0, P_DRAG1, P_DRAG2,
    P_MOTOR_TAU, P_CURVE_TRUE, P_SCALE, P_SAG, P_GROUND,
    P_YAW_W, P_GAIN0, P_GAIN1, P_GAIN2, P_RMAX0, P_RMAX1, P_RMAX2,
    P_KP0, P_KP1, P_KP2, P_KI0, P_KI1, P_KI2, P_KD0, P_KD1, P_KD2, P_KFF0, P_KFF1, P_KFF2,
    P_ILIM0, P_ILIM1, P_ILIM2, P_GYRO_HZ, P_DGYRO_HZ, P_MIX_R, P_MIX_P, P_MIX_Y, P_CURVE_AP, P_IFACTOR,
    PCONSTS
};

/* per-vehicle plant state after the 13 rigid-body values */
enum {
    S_RF = 13,       /* low-passed gyro (3) */
    S_HAS_PREV = 16, /* 1 once the gyro filter holds a sample */
    S_DF = 17,       /* low-passed rate derivative (3) */
    S_INT = 20,      /* rate integrator (3) */
    S_TAIL = 23,     /* the mixer's, motors' and ground's state, T_* below */
    SLEN = 36
};

/* the plant state both inner loops share, from a flavour's tail offset on */
enum {
    T_MOT = 0,      /* motor thrust fractions (4) */
    T_RUN = 4,      /* motor run time [s] */
    T_SATP = 5,     /* the mixer cut positive torque last step, per axis (3) */
    T_SATN = 8,     /* ... negative (3) */
    T_GROUND = 11,  /* on the ground after the last step */
    T_RUNNING = 12, /* the inner loop ran last step */
    TLEN = 13
};

static const double SX[4] = {-1.0, 1.0, 1.0, -1.0};
static const double SY[4] = {-1.0, 1.0, -1.0, 1.0};
static const double SZ[4] = {-1.0, -1.0, 1.0, 1.0};

static inline void qmul(const double *a, const double *b, double *o) {
    double aw = a[0], ax = a[1], ay = a[2], az = a[3], bw = b[0], bx = b[1], by = b[2], bz = b[3];
    o[0] = aw * bw - ax * bx - ay * by - az * bz;
    o[1] = aw * bx + ax * bw + ay * bz - az * by;
    o[2] = aw * by - ax * bz + ay * bw + az * bx;
    o[3] = aw * bz + ax * by - ay * bx + az * bw;
}

static inline void zaxis(const double *q, double *z) {
    double w = q[0], x = q[1], y = q[2], zz = q[3];
    z[0] = 2.0 * (x * zz + w * y);
    z[1] = 2.0 * (y * zz - w * x);
    z[2] = 1.0 - 2.0 * (x * x + y * y);
}

static inline double clamp1(double x) { return fmin_py(1.0, fmax_py(-1.0, x)); }

/* Px4AttitudeControl.update */
static void px4_att(const double *k, const double *q, const double *q_d, double *rate_sp) {
    double za[3], zb[3];
    zaxis(q, za);
    zaxis(q_d, zb);
    double c = za[0] * zb[0] + za[1] * zb[1] + za[2] * zb[2];
    double x = za[1] * zb[2] - za[2] * zb[1];
    double y = za[2] * zb[0] - za[0] * zb[2];
    double z = za[0] * zb[1] - za[1] * zb[0];
    double w = 1.0 + c;
    double n = sqrt(w * w + x * x + y * y + z * z);
    double qd_red[4];
    int none = n < 1e-9;
    double red[4] = {0.0, 0.0, 0.0, 0.0};
    if (!none) {
        red[0] = w / n, red[1] = x / n, red[2] = y / n, red[3] = z / n;
    }
    if (none || fabs(red[1]) > 1.0 - 1e-5 || fabs(red[2]) > 1.0 - 1e-5)
        memcpy(qd_red, q_d, sizeof qd_red);
    else
        qmul(red, q, qd_red);
    double qi[4] = {qd_red[0], -qd_red[1], -qd_red[2], -qd_red[3]}, dyaw[4];
    qmul(qi, q_d, dyaw);
    if (dyaw[0] < 0.0) {
        dyaw[0] = -dyaw[0], dyaw[1] = -dyaw[1], dyaw[2] = -dyaw[2], dyaw[3] = -dyaw[3];
    }
    double c0 = clamp1(dyaw[0]), c3 = clamp1(dyaw[3]), yw = k[P_YAW_W];
    double ys[4] = {cos(yw * acos(c0)), 0.0, 0.0, sin(yw * asin(c3))}, qd[4], qe[4];
    qmul(qd_red, ys, qd);
    double qc[4] = {q[0], -q[1], -q[2], -q[3]};
    qmul(qc, qd, qe);
    double sgn = qe[0] >= 0.0 ? 2.0 : -2.0;
    for (int i = 0; i < 3; i++) {
        double r = sgn * qe[i + 1] * k[P_GAIN0 + i];
        double lim = k[P_RMAX0 + i];
        rate_sp[i] = fmin_py(lim, fmax_py(-lim, r));
    }
}

static inline double lowpass_alpha(double cutoff_hz, double dt) {
    if (cutoff_hz <= 0.0) return 1.0;
    double rc = 1.0 / (2.0 * M_PI * cutoff_hz);
    return dt / (rc + dt);
}

/* Px4RateControl.update on the state row s */
static void px4_rate(const double *k, double *s, const double *w, const double *sp, double dt, int landed,
                     double a_g, double a_d, double *u) {
    int has_prev = s[S_HAS_PREV] != 0.0;
    double rf[3];
    for (int i = 0; i < 3; i++) rf[i] = has_prev ? s[S_RF + i] + a_g * (w[i] - s[S_RF + i]) : w[i];
    for (int i = 0; i < 3; i++) {
        double d_raw = (!has_prev || dt <= 0.0) ? 0.0 : (rf[i] - s[S_RF + i]) / dt;
        s[S_DF + i] += a_d * (d_raw - s[S_DF + i]);
        double e = sp[i] - rf[i];
        double ff = k[P_KFF0 + i] * sp[i];
        u[i] = k[P_KP0 + i] * e + s[S_INT + i] - k[P_KD0 + i] * s[S_DF + i] + ff;
        if (!landed && dt > 0.0) {
            if (s[S_TAIL + T_SATP + i] != 0.0) e = fmin_py(e, 0.0);
            if (s[S_TAIL + T_SATN + i] != 0.0) e = fmax_py(e, 0.0);
            double f = e / k[P_IFACTOR];
            f = fmax_py(0.0, 1.0 - f * f);
            double v = s[S_INT + i] + f * k[P_KI0 + i] * e * dt;
            if (isfinite(v)) {
                double lim = k[P_ILIM0 + i];
                s[S_INT + i] = fmin_py(lim, fmax_py(-lim, v));
            }
        }
    }
    for (int i = 0; i < 3; i++) s[S_RF + i] = rf[i];
    s[S_HAS_PREV] = 1.0;
}

/* sim.actuators.mix with the flavour's factors mixf (roll, pitch, yaw); saturation flags into tail t */
static void mix4(const double *mixf, double thrust, const double *u, double *f, double *t_st) {
    double kr = mixf[0], kp = mixf[1], ky = mixf[2];
    double ux = u[0], uy = u[1], uz = u[2];
    double t = fmin_py(fmax_py(thrust, 0.0), 1.0);
    double rp[4], hi, lo;
    for (int i = 0; i < 4; i++) rp[i] = kr * SX[i] * ux + kp * SY[i] * uy;
    hi = rp[0], lo = rp[0];
    for (int i = 1; i < 4; i++) {
        if (rp[i] > hi) hi = rp[i];
        if (rp[i] < lo) lo = rp[i];
    }
    if (t + hi > 1.0) t = fmax_py(0.0, 1.0 - hi);
    double scale_rp = 1.0;
    if (t + hi > 1.0 + 1e-9 && hi > 0.0) scale_rp = fmin_py(scale_rp, (1.0 - t) / hi);
    if (t + lo < -1e-9 && lo < 0.0) scale_rp = fmin_py(scale_rp, t / -lo);
    double yaw[4], scale_y = 1.0;
    for (int i = 0; i < 4; i++) {
        f[i] = t + scale_rp * rp[i];
        yaw[i] = ky * SZ[i] * uz;
    }
    for (int i = 0; i < 4; i++) {
        double y = yaw[i];
        if (y > 0.0 && f[i] + y > 1.0)
            scale_y = fmin_py(scale_y, fmax_py(0.0, 1.0 - f[i]) / y);
        else if (y < 0.0 && f[i] + y < 0.0)
            scale_y = fmin_py(scale_y, fmax_py(0.0, f[i]) / -y);
    }
    for (int i = 0; i < 4; i++) f[i] = fmin_py(1.0, fmax_py(0.0, f[i] + scale_y * yaw[i]));
    int cut_rp = scale_rp < 1.0 - 1e-9, cut_y = scale_y < 1.0 - 1e-9;
    double *sp = t_st + T_SATP, *sn = t_st + T_SATN;
    sp[0] = cut_rp && ux > 0.0, sp[1] = cut_rp && uy > 0.0, sp[2] = cut_y && uz > 0.0;
    sn[0] = cut_rp && ux < 0.0, sn[1] = cut_rp && uy < 0.0, sn[2] = cut_y && uz < 0.0;
}

static inline double curve_inverse(double t, double fac) {
    if (t <= 0.0) return 0.0;
    if (fac <= 1e-6) return fmin_py(t, 1.0);
    double b = 1.0 - fac;
    return fmin_py(1.0, (-b + sqrt(b * b + 4.0 * fac * t)) / (2.0 * fac));
}

/* QuadMotors.step's outputs from the thrust fractions g, then rotor_drag_force_n on the state at
 * the start of the step (q, v), the external force (not felt on the ground) and the RK4 step;
 * extra (NULL in lockstep): written {touchdown, touchdown speed [m/s], collective thrust [N]} */
static void forces_rk4(const double *k, double *s, double *t_st, const double *q, const double *v, int on_ground,
                       const double *ext_in, double dt, double *tau_out, double *extra) {
    double *g = t_st + T_MOT;
    double thrust_n = 0.25 * k[P_TMAX] * (g[0] + g[1] + g[2] + g[3]);
    double tau[3];
    tau[0] = 0.5 * k[P_TAUX] * (SX[0] * g[0] + SX[1] * g[1] + SX[2] * g[2] + SX[3] * g[3]);
    tau[1] = 0.5 * k[P_TAUY] * (SY[0] * g[0] + SY[1] * g[1] + SY[2] * g[2] + SY[3] * g[3]);
    tau[2] = 0.5 * k[P_TAUZ] * (SZ[0] * g[0] + SZ[1] * g[1] + SZ[2] * g[2] + SZ[3] * g[3]);
    double dx = 0.0, dy = 0.0, dz = 0.0, d0 = k[P_DRAG0], d1 = k[P_DRAG1], d2 = k[P_DRAG2];
    if (!(d0 == 0.0 && d1 == 0.0 && d2 == 0.0)) {
        double qw = q[0], x = q[1], y = q[2], z = q[3];
        double r00 = 1 - 2 * (y * y + z * z), r01 = 2 * (x * y - qw * z), r02 = 2 * (x * z + qw * y);
        double r10 = 2 * (x * y + qw * z), r11 = 1 - 2 * (x * x + z * z), r12 = 2 * (y * z - qw * x);
        double r20 = 2 * (x * z - qw * y), r21 = 2 * (y * z + qw * x), r22 = 1 - 2 * (x * x + y * y);
        double bx = d0 * (r00 * v[0] + r10 * v[1] + r20 * v[2]);
        double by = d1 * (r01 * v[0] + r11 * v[1] + r21 * v[2]);
        double bz = d2 * (r02 * v[0] + r12 * v[1] + r22 * v[2]);
        dx = -(r00 * bx + r01 * by + r02 * bz);
        dy = -(r10 * bx + r11 * by + r12 * bz);
        dz = -(r20 * bx + r21 * by + r22 * bz);
    }
    double e0 = on_ground ? 0.0 : ext_in[0], e1 = on_ground ? 0.0 : ext_in[1], e2 = on_ground ? 0.0 : ext_in[2];
    double ext[3] = {e0 + dx, e1 + dy, e2 + dz};
    t_st[T_GROUND] = rk4(k, s, thrust_n, tau, dt, ext, k[P_GROUND], extra);
    tau_out[0] = tau[0], tau_out[1] = tau[1], tau_out[2] = tau[2];
    if (extra) extra[2] = thrust_n;
}

/* InnerLoopPlant.step after the inner loop's torques u: mixer (mixf: roll, pitch, yaw factors,
 * then the autopilot's thrust-curve parameter), motors, drag, RK4; q, v the state at the start
 * of the step; tail t_st the T_* block of vehicle row s */
static void plant_tail(const double *k, double *s, double *t_st, const double *mixf, double thrust_norm,
                       const double *u, const double *q, const double *v, int on_ground, const double *ext_in,
                       double dt, double a_m, double *tau_out, double *extra) {
    double f[4];
    mix4(mixf, thrust_norm, u, f, t_st);
    /* QuadMotors.step */
    double *g = t_st + T_MOT, fac = k[P_CURVE_TRUE];
    t_st[T_RUN] += dt;
    double sag = k[P_SAG] * t_st[T_RUN] / 60.0;
    double scale = k[P_SCALE] * fmax_py(0.0, 1.0 - sag);
    for (int i = 0; i < 4; i++) {
        double cmd = curve_inverse(f[i], mixf[3]);
        double c = fmin_py(1.0, fmax_py(0.0, cmd));
        g[i] += a_m * (scale * (fac * c * c + (1.0 - fac) * c) - g[i]);
    }
    forces_rk4(k, s, t_st, q, v, on_ground, ext_in, dt, tau_out, extra);
}

/* InnerLoopPlant.step with the motors off (q_d None): the inner loop stops (it is reset when it
 * runs again), the motors spin down (QuadMotors.step without commands), drag and RK4 as above */
static void plant_off(const double *k, double *s, double *t_st, int on_ground, const double *ext_in, double dt,
                      double a_m, double *tau_out, double *extra) {
    double q[4] = {s[6], s[7], s[8], s[9]}, v[3] = {s[3], s[4], s[5]};
    double *g = t_st + T_MOT;
    t_st[T_RUNNING] = 0.0;
    for (int i = 0; i < 4; i++) {
        g[i] -= a_m * g[i];
        if (g[i] < 1e-9) g[i] = 0.0;
    }
    forces_rk4(k, s, t_st, q, v, on_ground, ext_in, dt, tau_out, extra);
}

/* one InnerLoopPlant step of vehicle row s (SimVehicle's view: thrust_norm, ext zero on the ground) */
static void px4_plant_step(const double *k, double *s, const double *q_d, double thrust_norm, const double *ext_in,
                           double dt, double a_g, double a_d, double a_m, double *tau_out, double *extra) {
    double q[4] = {s[6], s[7], s[8], s[9]}, w[3] = {s[10], s[11], s[12]}, v[3] = {s[3], s[4], s[5]};
    double *t_st = s + S_TAIL;
    int on_ground = t_st[T_GROUND] != 0.0;
    if (t_st[T_RUNNING] == 0.0) { /* Px4InnerLoop.reset: the rate controller forgets */
        for (int i = 0; i < 3; i++) s[S_INT + i] = s[S_RF + i] = s[S_DF + i] = 0.0;
        s[S_HAS_PREV] = 0.0;
        t_st[T_RUNNING] = 1.0;
    }
    double sp[3], u[3];
    px4_att(k, q, q_d, sp);
    px4_rate(k, s, w, sp, dt, on_ground, a_g, a_d, u);
    double mixf[4] = {k[P_MIX_R], k[P_MIX_P], k[P_MIX_Y], k[P_CURVE_AP]};
    plant_tail(k, s, t_st, mixf, thrust_norm, u, q, v, on_ground, ext_in, dt, a_m, tau_out, extra);
}

/* ---- ArduCopter's own inner loop: sim/inner/ardupilot.py (ArduPilotInnerLoop: input shaping,
 * angle P, AC_PID rate loops), then the same mixer (ArduPilot's factors), motors, drag and RK4,
 * the same arithmetic in the same order. The first 17 constants are the P_MASS..P_GROUND of
 * the PX4 table. */

enum {
    A_INPUT_TC = P_GROUND + 1, A_FF_ENAB, A_ANG_P0, A_ANG_P1, A_ANG_P2, A_ACC0, A_ACC1, A_ACC2,
    A_RMAX0, A_RMAX1, A_RMAX2, A_ACC_RP_MIN, A_ACC_RP_MAX, A_ACC_Y_MIN, A_ACC_Y_MAX, A_THRUST_ERR,
    A_KP0, A_KP1, A_KP2, A_KI0, A_KI1, A_KI2, A_KD0, A_KD1, A_KD2, A_KFF0, A_KFF1, A_KFF2,
    A_IMAX0, A_IMAX1, A_IMAX2, A_FLTT0, A_FLTT1, A_FLTT2, A_FLTE0, A_FLTE1, A_FLTE2,
    A_FLTD0, A_FLTD1, A_FLTD2, A_MIX_R, A_MIX_P, A_MIX_Y, A_CURVE_AP, ACONSTS
};

/* per-vehicle state: the 13 rigid-body values, the shared tail, then the inner loop's */
enum {
    R_TAIL = 13,               /* T_* block */
    R_TQ = R_TAIL + TLEN,      /* attitude target (4) */
    R_TR = R_TQ + 4,           /* the target's rate [rad/s, its frame] (3) */
    R_INT = R_TR + 3,          /* rate integrators (3) */
    R_TF = R_INT + 3,          /* low-passed rate target (3) */
    R_EF = R_TF + 3,           /* low-passed rate error (3) */
    R_EP = R_EF + 3,           /* last step's filtered error (3) */
    R_DF = R_EP + 3,           /* low-passed derivative (3) */
    R_HAS_PREV = R_DF + 3,     /* 1 once the rate filters hold a sample */
    ALEN
};

/* sim.inner.ardupilot.sqrt_controller */
static double sqrt_ctrl(double error, double p, double accel_max, double dt) {
    double rate;
    if (accel_max <= 0.0) {
        rate = error * p;
    } else if (p == 0.0) {
        rate = copysign(sqrt(2.0 * accel_max * fabs(error)), error);
    } else {
        double linear = accel_max / (p * p);
        if (error > linear)
            rate = sqrt(2.0 * accel_max * (error - linear / 2.0));
        else if (error < -linear)
            rate = -sqrt(2.0 * accel_max * (-error - linear / 2.0));
        else
            rate = error * p;
    }
    if (dt > 0.0) {
        double cap = fabs(error) / dt;
        rate = fmin_py(cap, fmax_py(-cap, rate));
    }
    return rate;
}

/* _to_rotvec */
static void to_rotvec(const double *q, double *v) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    if (w < 0.0) w = -w, x = -x, y = -y, z = -z;
    double s = sqrt(x * x + y * y + z * z);
    if (s < 1e-12) {
        v[0] = 2.0 * x, v[1] = 2.0 * y, v[2] = 2.0 * z;
        return;
    }
    double a = 2.0 * atan2(s, w) / s;
    v[0] = a * x, v[1] = a * y, v[2] = a * z;
}

/* _from_rotvec */
static void from_rotvec(const double *v, double *q) {
    double a = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    if (a < 1e-12) {
        q[0] = 1.0, q[1] = 0.5 * v[0], q[2] = 0.5 * v[1], q[3] = 0.5 * v[2];
        return;
    }
    double s = sin(0.5 * a) / a;
    q[0] = cos(0.5 * a), q[1] = s * v[0], q[2] = s * v[1], q[3] = s * v[2];
}

static inline void conj4(const double *q, double *o) { o[0] = q[0], o[1] = -q[1], o[2] = -q[2], o[3] = -q[3]; }

/* thrust_heading_error(target, q): err (3), returns the tilt error angle */
static double thrust_heading_error(const double *target, const double *q, double *err) {
    double za[3], zb[3], red[4], qc[4], t1[4], qtb[4], tilt[3], rq[4], rqc[4], rest[4];
    zaxis(q, za);
    zaxis(target, zb);
    double c = za[0] * zb[0] + za[1] * zb[1] + za[2] * zb[2];
    double x = za[1] * zb[2] - za[2] * zb[1];
    double y = za[2] * zb[0] - za[0] * zb[2];
    double z = za[0] * zb[1] - za[1] * zb[0];
    double w = 1.0 + c;
    double n = sqrt(w * w + x * x + y * y + z * z);
    if (n < 1e-9)
        red[0] = 0.0, red[1] = 1.0, red[2] = 0.0, red[3] = 0.0;
    else
        red[0] = w / n, red[1] = x / n, red[2] = y / n, red[3] = z / n;
    conj4(q, qc);
    qmul(qc, red, t1);
    qmul(t1, q, qtb);
    to_rotvec(qtb, tilt);
    qmul(red, q, rq);
    conj4(rq, rqc);
    qmul(rqc, target, rest);
    if (rest[0] < 0.0) rest[0] = -rest[0], rest[1] = -rest[1], rest[2] = -rest[2], rest[3] = -rest[3];
    err[0] = tilt[0], err[1] = tilt[1], err[2] = 2.0 * atan2(rest[3], rest[0]);
    return sqrt(tilt[0] * tilt[0] + tilt[1] * tilt[1]);
}

/* ArduPilotAttitudeControl.update (with _shape) on the state row s */
static void ap_att(const double *k, double *s, const double *q, const double *q_d, const double *w, double dt,
                   double *out) {
    double *tq = s + R_TQ, *tr = s + R_TR;
    if (k[A_FF_ENAB] == 0.0) {
        memcpy(tq, q_d, 4 * sizeof(double));
        tr[0] = tr[1] = tr[2] = 0.0;
    } else {
        double tc[4], e4[4], err[3], dq[4], nq[4], rv[3];
        conj4(tq, tc);
        qmul(tc, q_d, e4);
        to_rotvec(e4, err);
        for (int i = 0; i < 3; i++) {
            double a = k[A_ACC0 + i];
            double want = sqrt_ctrl(err[i], 1.0 / k[A_INPUT_TC], a, dt);
            double rm = k[A_RMAX0 + i];
            if (rm > 0.0) want = fmin_py(rm, fmax_py(-rm, want));
            if (a > 0.0) {
                double step = a * dt, cur = tr[i];
                want = fmin_py(cur + step, fmax_py(cur - step, want));
            }
            tr[i] = want;
        }
        for (int i = 0; i < 3; i++) rv[i] = tr[i] * dt;
        from_rotvec(rv, dq);
        qmul(tq, dq, nq);
        double nn = sqrt(nq[0] * nq[0] + nq[1] * nq[1] + nq[2] * nq[2] + nq[3] * nq[3]);
        tq[0] = nq[0] / nn, tq[1] = nq[1] / nn, tq[2] = nq[2] / nn, tq[3] = nq[3] / nn;
    }
    double err[3];
    double tilt_err = thrust_heading_error(tq, q, err);
    for (int i = 0; i < 3; i++) {
        double a = k[A_ACC0 + i] / 2.0;
        if (i < 2)
            a = fmin_py(k[A_ACC_RP_MAX], fmax_py(k[A_ACC_RP_MIN], a));
        else
            a = fmin_py(k[A_ACC_Y_MAX], fmax_py(k[A_ACC_Y_MIN], a));
        out[i] = sqrt_ctrl(err[i], k[A_ANG_P0 + i], a, dt);
        double rm = k[A_RMAX0 + i];
        if (rm > 0.0) out[i] = fmin_py(rm, fmax_py(-rm, out[i]));
    }
    /* feed-forward of the target's rate, rotated from the target frame into the body (_rotate) */
    double qc[4], r[4];
    conj4(q, qc);
    qmul(qc, tq, r);
    double rw = r[0], rx = r[1], ry = r[2], rz = r[3];
    double t0 = 2.0 * (ry * tr[2] - rz * tr[1]);
    double t1 = 2.0 * (rz * tr[0] - rx * tr[2]);
    double t2 = 2.0 * (rx * tr[1] - ry * tr[0]);
    double ff0 = tr[0] + rw * t0 + (ry * t2 - rz * t1);
    double ff1 = tr[1] + rw * t1 + (rz * t0 - rx * t2);
    double ff2 = tr[2] + rw * t2 + (rx * t1 - ry * t0);
    double te = k[A_THRUST_ERR];
    out[0] += ff0;
    out[1] += ff1;
    if (tilt_err > 2.0 * te) {
        out[2] = w[2];
    } else if (tilt_err > te) {
        double kk = 1.0 - (tilt_err - te) / te;
        out[2] = w[2] * (1.0 - kk) + (out[2] + ff2) * kk;
    } else {
        out[2] += ff2;
    }
}

/* ArduPilotRateControl.update on the state row s; a: the filters' alphas (t, e, d per axis) */
static void ap_rate(const double *k, double *s, const double *w, const double *target, double dt, int landed,
                    const double *a_t, const double *a_e, const double *a_d, double *u) {
    int first = s[R_HAS_PREV] == 0.0;
    const double *satp = s + R_TAIL + T_SATP, *satn = s + R_TAIL + T_SATN;
    if (first)
        for (int i = 0; i < 3; i++) s[R_TF + i] = target[i];
    for (int i = 0; i < 3; i++) {
        double tf = s[R_TF + i] + a_t[i] * (target[i] - s[R_TF + i]);
        s[R_TF + i] = tf;
        double e_raw = tf - w[i];
        double ef = first ? e_raw : s[R_EF + i] + a_e[i] * (e_raw - s[R_EF + i]);
        s[R_EF + i] = ef;
        if (!first && dt > 0.0) s[R_DF + i] += a_d[i] * ((ef - s[R_EP + i]) / dt - s[R_DF + i]);
        if (!landed && dt > 0.0) {
            int limited = (satp[i] != 0.0 && ef > 0.0) || (satn[i] != 0.0 && ef < 0.0);
            if (!limited) {
                double m = k[A_IMAX0 + i];
                s[R_INT + i] = fmin_py(m, fmax_py(-m, s[R_INT + i] + ef * k[A_KI0 + i] * dt));
            }
        }
        u[i] = k[A_KP0 + i] * ef + s[R_INT + i] + k[A_KD0 + i] * s[R_DF + i] + k[A_KFF0 + i] * tf;
        s[R_EP + i] = ef;
    }
    s[R_HAS_PREV] = 1.0;
}

static void ap_plant_step(const double *k, double *s, const double *q_d, double thrust_norm, const double *ext_in,
                          double dt, const double *a_t, const double *a_e, const double *a_d, double a_m,
                          double *tau_out, double *extra) {
    double q[4] = {s[6], s[7], s[8], s[9]}, w[3] = {s[10], s[11], s[12]}, v[3] = {s[3], s[4], s[5]};
    double *t_st = s + R_TAIL;
    int on_ground = t_st[T_GROUND] != 0.0;
    if (t_st[T_RUNNING] == 0.0) { /* ArduPilotInnerLoop.reset(q): filters forget, target on q */
        for (int i = 0; i < 3; i++) s[R_INT + i] = s[R_EF + i] = s[R_DF + i] = s[R_TR + i] = 0.0;
        s[R_HAS_PREV] = 0.0;
        memcpy(s + R_TQ, q, sizeof q);
        t_st[T_RUNNING] = 1.0;
    }
    double sp[3], u[3];
    ap_att(k, s, q, q_d, w, dt, sp);
    ap_rate(k, s, w, sp, dt, on_ground, a_t, a_e, a_d, u);
    double mixf[4] = {k[A_MIX_R], k[A_MIX_P], k[A_MIX_Y], k[A_CURVE_AP]};
    plant_tail(k, s, t_st, mixf, thrust_norm, u, q, v, on_ground, ext_in, dt, a_m, tau_out, extra);
}

/* the ArduPilot rate loop's target, error and derivative filters' factors (per axis) at step dt */
static void ap_filter_alphas(const double *k, double dt, double *a_t, double *a_e, double *a_d) {
    for (int i = 0; i < 3; i++) {
        a_t[i] = lowpass_alpha(k[A_FLTT0 + i], dt);
        a_e[i] = lowpass_alpha(k[A_FLTE0 + i], dt);
        a_d[i] = lowpass_alpha(k[A_FLTD0 + i], dt);
    }
}

enum { FLAVOUR_PX4, FLAVOUR_AP };

/* px4_plant / ardupilot_plant: parse, check, run the steps with the GIL released */
static PyObject *own_plant(PyObject *args, int flavour) {
    PyObject *ox, *oq, *ot, *oe, *ok, *otau;
    Py_ssize_t steps;
    double dt;
    Py_ssize_t slen = flavour == FLAVOUR_PX4 ? SLEN : ALEN, nk = flavour == FLAVOUR_PX4 ? PCONSTS : ACONSTS;
    if (!PyArg_ParseTuple(args, "OOOOOndO", &ox, &oq, &ot, &oe, &ok, &steps, &dt, &otau)) return NULL;
    Py_buffer bt;
    if (PyObject_GetBuffer(ot, &bt, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    Py_ssize_t n = bt.len / 8;
    PyBuffer_Release(&bt);
    if (n < 1 || steps < 0 || !(dt > 0.0))
        return PyErr_Format(PyExc_ValueError, "need >= 1 vehicle, >= 0 steps and dt > 0");
    Py_buffer bx, bq, be, bk, btau;
    if (get_buf(ox, &bx, slen * n, 1, "x") < 0) return NULL;
    if (get_buf(oq, &bq, 4 * n, 0, "q_d") < 0) goto f_x;
    if (get_buf(ot, &bt, n, 0, "thrust_norm") < 0) goto f_q;
    if (get_buf(oe, &be, 3 * n, 0, "ext") < 0) goto f_t;
    if (get_buf(ok, &bk, nk, 0, "consts") < 0) goto f_e;
    if (get_buf(otau, &btau, 3 * n, 1, "tau") < 0) goto f_k;
    double *x = bx.buf, *tau = btau.buf;
    const double *qd = bq.buf, *th = bt.buf, *ext = be.buf, *k = bk.buf;
    Py_BEGIN_ALLOW_THREADS
    double a_m = k[P_MOTOR_TAU] <= 0.0 ? 1.0 : 1.0 - exp(-dt / k[P_MOTOR_TAU]);
    if (flavour == FLAVOUR_PX4) {
        double a_g = lowpass_alpha(k[P_GYRO_HZ], dt), a_d = lowpass_alpha(k[P_DGYRO_HZ], dt);
        for (Py_ssize_t step = 0; step < steps; step++)
            for (Py_ssize_t i = 0; i < n; i++)
                px4_plant_step(k, x + SLEN * i, qd + 4 * i, th[i], ext + 3 * i, dt, a_g, a_d, a_m, tau + 3 * i, NULL);
    } else {
        double a_t[3], a_e[3], a_d[3];
        ap_filter_alphas(k, dt, a_t, a_e, a_d);
        for (Py_ssize_t step = 0; step < steps; step++)
            for (Py_ssize_t i = 0; i < n; i++)
                ap_plant_step(k, x + ALEN * i, qd + 4 * i, th[i], ext + 3 * i, dt, a_t, a_e, a_d, a_m, tau + 3 * i, NULL);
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

/* plant_step(flavour, x, q_d, thrust_norm, ext, consts, dt, on_ground, out): one physics step of
 * one vehicle (row x) as sim.vehicle.SimVehicle steps its sim.plant.InnerLoopPlant; q_d None =
 * motors off. Runs with the GIL held: one step is shorter than releasing and taking it back. */
static PyObject *plant_step(PyObject *self, PyObject *args) {
    PyObject *ox, *oq, *oe, *ok, *oout;
    int flavour, on_ground;
    double thrust_norm, dt;
    if (!PyArg_ParseTuple(args, "iOOdOOdpO", &flavour, &ox, &oq, &thrust_norm, &oe, &ok, &dt, &on_ground, &oout))
        return NULL;
    if (flavour != FLAVOUR_PX4 && flavour != FLAVOUR_AP) return PyErr_Format(PyExc_ValueError, "unknown flavour %d", flavour);
    if (!(dt > 0.0)) return PyErr_Format(PyExc_ValueError, "need dt > 0");
    int px4 = flavour == FLAVOUR_PX4;
    Py_ssize_t slen = px4 ? SLEN : ALEN, nk = px4 ? PCONSTS : ACONSTS, tail = px4 ? S_TAIL : R_TAIL;
    int motors_on = oq != Py_None;
    Py_buffer bx, bq, be, bk, bo;
    if (get_buf(ox, &bx, slen, 1, "x") < 0) return NULL;
    if (motors_on && get_buf(oq, &bq, 4, 0, "q_d") < 0) goto f_x;
    if (get_buf(oe, &be, 3, 0, "ext") < 0) goto f_q;
    if (get_buf(ok, &bk, nk, 0, "consts") < 0) goto f_e;
    if (get_buf(oout, &bo, 7, 1, "out") < 0) goto f_k;
    double *x = bx.buf, *out = bo.buf;
    const double *ext = be.buf, *k = bk.buf;
    double *t_st = x + tail;
    t_st[T_GROUND] = on_ground ? 1.0 : 0.0;
    double a_m = k[P_MOTOR_TAU] <= 0.0 ? 1.0 : 1.0 - exp(-dt / k[P_MOTOR_TAU]);
    /* out: on_ground, touchdown, touchdown speed [m/s], thrust [N], torque [N m, FLU] (3) */
    double *extra = out + 1, *tau = out + 4;
    if (!motors_on) {
        plant_off(k, x, t_st, on_ground, ext, dt, a_m, tau, extra);
    } else if (px4) {
        double a_g = lowpass_alpha(k[P_GYRO_HZ], dt), a_d = lowpass_alpha(k[P_DGYRO_HZ], dt);
        px4_plant_step(k, x, bq.buf, thrust_norm, ext, dt, a_g, a_d, a_m, tau, extra);
    } else {
        double a_t[3], a_e[3], a_d[3];
        ap_filter_alphas(k, dt, a_t, a_e, a_d);
        ap_plant_step(k, x, bq.buf, thrust_norm, ext, dt, a_t, a_e, a_d, a_m, tau, extra);
    }
    out[0] = t_st[T_GROUND];
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bk);
    PyBuffer_Release(&be);
    if (motors_on) PyBuffer_Release(&bq);
    PyBuffer_Release(&bx);
    Py_RETURN_NONE;
f_k:
    PyBuffer_Release(&bk);
f_e:
    PyBuffer_Release(&be);
f_q:
    if (motors_on) PyBuffer_Release(&bq);
f_x:
    PyBuffer_Release(&bx);
    return NULL;
}

static PyObject *px4_plant(PyObject *self, PyObject *args) { return own_plant(args, FLAVOUR_PX4); }

static PyObject *ardupilot_plant(PyObject *self, PyObject *args) { return own_plant(args, FLAVOUR_AP); }

static PyMethodDef methods[] = {
    {"eq16_rk4", eq16_rk4, METH_VARARGS, "Eq. 16 then RK4 of eq. 1 for n vehicles over steps (see sim/lockstep.py)."},
    {"px4_plant", px4_plant, METH_VARARGS, "PX4's inner loop, mixer, motors, drag and RK4 for n vehicles over steps."},
    {"ardupilot_plant", ardupilot_plant, METH_VARARGS,
     "ArduCopter's inner loop, mixer, motors, drag and RK4 for n vehicles over steps."},
    {"plant_step", plant_step, METH_VARARGS,
     "One real-time physics step of one vehicle's own plant (see sim/plant.py CompiledPlant)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_inner_c", "Compiled lockstep inner step.", -1, methods};

PyMODINIT_FUNC PyInit__inner_c(void) {
    PyObject *mod = PyModule_Create(&module);
    if (mod && (PyModule_AddIntConstant(mod, "API", 3) < 0 || PyModule_AddIntConstant(mod, "CONSTS", CONSTS) < 0 ||
                PyModule_AddIntConstant(mod, "PX4_CONSTS", PCONSTS) < 0 || PyModule_AddIntConstant(mod, "PX4_STATE", SLEN) < 0 ||
                PyModule_AddIntConstant(mod, "PX4_GROUND", S_TAIL + T_GROUND) < 0 ||
                PyModule_AddIntConstant(mod, "AP_CONSTS", ACONSTS) < 0 || PyModule_AddIntConstant(mod, "AP_STATE", ALEN) < 0 ||
                PyModule_AddIntConstant(mod, "AP_GROUND", R_TAIL + T_GROUND) < 0 ||
                PyModule_AddIntConstant(mod, "PX4_INT", S_INT) < 0 || PyModule_AddIntConstant(mod, "AP_INT", R_INT) < 0 ||
                PyModule_AddIntConstant(mod, "PX4_MOTORS", S_TAIL + T_MOT) < 0 ||
                PyModule_AddIntConstant(mod, "AP_MOTORS", R_TAIL + T_MOT) < 0 ||
                PyModule_AddIntConstant(mod, "FLAVOUR_PX4", FLAVOUR_PX4) < 0 ||
                PyModule_AddIntConstant(mod, "FLAVOUR_AP", FLAVOUR_AP) < 0)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
