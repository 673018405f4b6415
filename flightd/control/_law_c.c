/*
 * Compiled control law of one tick: flightd.vehicle.control_step.ControlStep.step (optional
 * extension, built by setup.py). Runs on the control thread, one call per tick.
 *
 * The same arithmetic as the pure Python, operation for operation, so both give the same bits:
 * the velocity lag compensator (control/velocity.py), the hover-thrust estimator and its input
 * filter (control/hover_thrust.py, control_step.py), the phase reference, the geofence clip,
 * eq. 5's bounded force with its overflow-safe path (control/position.py, control/bounded.py),
 * the attitude reference, the NED Euler angles (geometry/quaternion.py, geometry/frames.py), the
 * thrust map and the target yaw. Python's min(a, b) / max(a, b) keep their NaN behaviour
 * (py_min, py_max), math.hypot is the interpreter's own (py_hypot calls it), math.atan2 keeps
 * its special cases, math.degrees its constant.
 *
 * Law() holds the constants (configure) and every state the tick changes; ControlStep's compiled
 * form reads and writes that state through properties, so the pure step runs on the same state.
 * tick(now_s, p_m, v_m_s, q, target_p_m=None, target_fresh=False, plan=None) returns the
 * Setpoint. Inputs it does not take as they are (not a float / a tuple of floats / a float64
 * vector of the right length, an odd plan, an unknown phase, a yaw the pure code would refuse)
 * go, before any state changes, to the fallback (the pure step), whose result or error is
 * returned: the error behaviour is the pure code's by construction.
 * The module's API constant (1) names this interface and the order of configure's constants.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <float.h>
#include <math.h>
#include <string.h>

enum { PH_IDLE = 0, PH_TAKEOFF, PH_TRACK, PH_HOLD, PH_LAND };

/* the order of configure()'s constants (control_step.py builds the same list) */
enum {
    K_KTKA0, K_KTKA1, K_KTKA2, K_KA0, K_KA1, K_KA2, K_KB0, K_KB1, K_KB2, K_KT0, K_KT1, K_KT2,
    K_B_XY, K_B_Z, K_A_XY, K_A_Z, K_MASS, K_GRAV,
    K_LO0, K_LO1, K_LO2, K_HI0, K_HI1, K_HI2,
    K_TAU, K_COMP_G, K_COMP_GAP, K_MIN_AXIS_Z,
    K_CLIMB, K_CLIMB_MAX, K_IDLE_THRUST, K_HOVER_CFG,
    K_EST_ON, K_E_MIN, K_E_MAX, K_E_Q2, K_E_GATE2, K_E_TAU, K_E_MIN_UP, K_E_G, K_LIFTOFF,
    K_ALT, K_TAKEOFF_RATE, K_LANDING_RATE, K_GROUND_ALT, K_PLAN_TIMEOUT, K_FILTER_C, K_EST_GAP,
    K_LAND_BELOW,
    K_COUNT
};

typedef struct {
    PyObject_HEAD
    double k[K_COUNT];
    int configured;
    PyObject *setpoint_type;
    PyObject *fallback;
    /* phase bookkeeping */
    int phase;
    double t0, ax, ay, az, ground_z, yaw_hold;
    char anchor_ok, anchor_dirty, touchdown, holding;
    /* velocity lag compensator */
    double acc_x, acc_y, comp_t;
    char comp_has_t;
    /* estimator input filter */
    double last_thrust, est_t, est_vz, est_accel, est_thrust_up;
    char est_has_t;
    /* hover-thrust estimator */
    double h, var, accel_var, innov, ratio;
    long long accepted, rejected;
} Law;

static PyObject *s_t_s, *s_p_d_m, *s_v_d_m_s, *s_idle, *s_touchdown, *s_empty, *s_lost, *s_stale,
    *s_clipped, *s_lost_clipped, *s_stale_clipped, *s_fields[11], *s_kwnames[7];

/* -- Python's semantics on doubles ----------------------------------------------------------- */

/* min(a, b) / max(a, b): the first argument unless the second compares below / above it */
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double py_max(double a, double b) { return b > a ? b : a; }

static inline double py_atan2(double y, double x) {
    /* CPython's m_atan2: C99 Annex F special values whatever the libm */
    if (isnan(x) || isnan(y)) return NAN;
    if (isinf(y)) {
        if (isinf(x)) return copysign(copysign(1., x) == 1. ? 0.25 * M_PI : 0.75 * M_PI, y);
        return copysign(0.5 * M_PI, y);
    }
    if (isinf(x) || y == 0.) return copysign(1., x) == 1. ? copysign(0., y) : copysign(M_PI, y);
    return atan2(y, x);
}

static const double RAD_TO_DEG = 180.0 / M_PI;

/* math.hypot itself: CPython's algorithm is its own (not the C library's, which differs in the
 * last bit now and then) and has changed between versions for subnormal inputs, so the tick asks
 * the running interpreter instead of reimplementing it; a few calls per tick, the GIL held. Only
 * where the call itself fails (no memory for two floats) the C library answers. */
static PyObject *math_hypot;

static double py_hypot(double x, double y) {
    PyObject *args[2] = {PyFloat_FromDouble(x), PyFloat_FromDouble(y)};
    double h = NAN;
    PyObject *r = NULL;
    if (args[0] && args[1]) r = PyObject_Vectorcall(math_hypot, args, 2, NULL);
    Py_XDECREF(args[0]);
    Py_XDECREF(args[1]);
    if (r) {
        h = PyFloat_AsDouble(r);
        Py_DECREF(r);
    }
    if (!r || (h == -1.0 && PyErr_Occurred())) {
        PyErr_Clear();
        h = hypot(x, y);
    }
    return h;
}

/* -- the geometry (flightd.geometry.quaternion / frames) ------------------------------------- */

static inline void qmul(const double *a, const double *b, double *o) {
    double aw = a[0], ax = a[1], ay = a[2], az = a[3], bw = b[0], bx = b[1], by = b[2], bz = b[3];
    o[0] = aw * bw - ax * bx - ay * by - az * bz;
    o[1] = aw * bx + ax * bw + ay * bz - az * by;
    o[2] = aw * by - ax * bz + ay * bw + az * bx;
    o[3] = aw * bz + ax * by - ay * bx + az * bw;
}

/* to_euler_zyx: (roll, pitch, yaw), rad */
static void euler_zyx(const double *q, double *roll, double *pitch, double *yaw) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    double sinp = 2.0 * (w * y - z * x);
    sinp = py_max(-1.0, py_min(1.0, sinp));
    *pitch = asin(sinp);
    if (fabs(sinp) > 1.0 - 1e-10) {
        double yw = sinp > 0 ? 2.0 * py_atan2(z, w) : -2.0 * py_atan2(z, w);
        *roll = 0.0;
        *yaw = py_atan2(sin(yw), cos(yw));
        return;
    }
    *roll = py_atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y));
    *yaw = py_atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
}

/* frames.Q_NED_ENU: [0, 1/sqrt(2), 1/sqrt(2), 0] (set at import, the same rounding as frames._S) */
static double Q_NED_ENU[4] = {0.0, 0.0, 0.0, 0.0};
static const double Q_FLU_FRD[4] = {0.0, 1.0, 0.0, 0.0};

/* frames.attitude_to_euler_ned_deg */
static void euler_ned_deg(const double *q_enu, double *r, double *p, double *y) {
    double a[4], b[4];
    qmul(Q_NED_ENU, q_enu, a);
    qmul(a, Q_FLU_FRD, b);
    if (b[0] < 0.0) {
        b[0] = -b[0];
        b[1] = -b[1];
        b[2] = -b[2];
        b[3] = -b[3];
    }
    double rr, pp, yy;
    euler_zyx(b, &rr, &pp, &yy);
    *r = RAD_TO_DEG * rr;
    *p = RAD_TO_DEG * pp;
    *y = RAD_TO_DEG * yy;
}

static inline void cross(double a0, double a1, double a2, double b0, double b1, double b2, double *o) {
    o[0] = a1 * b2 - a2 * b1;
    o[1] = a2 * b0 - a0 * b2;
    o[2] = a0 * b1 - a1 * b0;
}

/* shortest_arc_wxyz(a, b) */
static void shortest_arc(const double *a, const double *b, double *q) {
    double a0 = a[0], a1 = a[1], a2 = a[2], b0 = b[0], b1 = b[1], b2 = b[2], xyz[3];
    double c = py_max(-1.0, py_min(1.0, a0 * b0 + a1 * b1 + a2 * b2));
    cross(a0, a1, a2, b0, b1, b2, xyz);
    double x = xyz[0], y = xyz[1], z = xyz[2];
    double s = sqrt(x * x + y * y + z * z);
    if (s < 1e-12) {
        if (c > 0.0) {
            q[0] = 1.0;
            q[1] = q[2] = q[3] = 0.0;
            return;
        }
        double pv[3];
        cross(a0, a1, a2, 1.0, 0.0, 0.0, pv);
        if (sqrt(pv[1] * pv[1] + pv[2] * pv[2]) < 1e-6) cross(a0, a1, a2, 0.0, 1.0, 0.0, pv);
        double n = sqrt(pv[0] * pv[0] + pv[1] * pv[1] + pv[2] * pv[2]);
        q[0] = 0.0;
        q[1] = pv[0] / n;
        q[2] = pv[1] / n;
        q[3] = pv[2] / n;
        return;
    }
    double w;
    if (c < 0.0) {
        double u0 = a0 + b0, u1 = a1 + b1, u2 = a2 + b2;
        w = 0.5 * (u0 * u0 + u1 * u1 + u2 * u2);
    } else {
        w = 1.0 + c;
    }
    double n = sqrt(w * w + s * s);
    q[0] = w / n;
    q[1] = x / n;
    q[2] = y / n;
    q[3] = z / n;
}

/* position.attitude_reference_wxyz(f, yaw) */
static void attitude_reference(const double *f, double yaw, double *q) {
    double fx = f[0], fy = f[1], fz = f[2], qt[4], qz[4];
    double n = sqrt(fx * fx + fy * fy + fz * fz);
    if (!(n > 1e-9)) {
        qt[0] = 1.0;
        qt[1] = qt[2] = qt[3] = 0.0;
    } else {
        static const double ZT[3] = {0.0, 0.0, 1.0};
        double u[3] = {fx / n, fy / n, fz / n};
        shortest_arc(ZT, u, qt);
    }
    double hh = 0.5 * yaw;
    qz[0] = cos(hh);
    qz[1] = 0.0;
    qz[2] = 0.0;
    qz[3] = sin(hh);
    qmul(qt, qz, q);
}

/* -- eq. 5 (control/position.py, control/bounded.py) ----------------------------------------- */

static void direction_xy(double *x, double *y) {
    if (*x != *x || *y != *y) {
        *x = *y = NAN;
        return;
    }
    int ix = isinf(*x) != 0, iy = isinf(*y) != 0;
    if (ix || iy) {
        *x = ix ? copysign(1.0, *x) : 0.0;
        *y = iy ? copysign(1.0, *y) : 0.0;
    } else {
        double m = py_max(fabs(*x), fabs(*y));
        *x = *x / m;
        *y = *y / m;
    }
    double n = py_hypot(*x, *y);
    *x = *x / n;
    *y = *y / n;
}

static void sigma_cyl(double *x, double *y, double *z, double b_xy, double b_z) {
    double n = py_hypot(*x, *y);
    if (n > b_xy) {
        if (n == INFINITY) {
            direction_xy(x, y);
            n = 1.0;
        }
        double s = b_xy / n;
        *x *= s;
        *y *= s;
    } else if (n != n) {
        *x = *y = NAN;
    }
    if (*z > b_z)
        *z = b_z;
    else if (*z < -b_z)
        *z = -b_z;
}

static inline double overflow_safe_sum(double c, double p, double d, double v, double u) {
    return 4.0 * (c * (0.25 * p - 0.25 * d) + (0.25 * v - 0.25 * u));
}

static void force_xyz(const Law *L, const double *p, const double *v, const double *pd, const double *vd,
                      double *out) {
    const double *k = L->k;
    double c0 = k[K_KTKA0], c1 = k[K_KTKA1], c2 = k[K_KTKA2];
    double ex = p[0] - pd[0], ey = p[1] - pd[1], ez = p[2] - pd[2];
    double fx = v[0] - vd[0], fy = v[1] - vd[1], fz = v[2] - vd[2];
    double wx = c0 * ex + fx, wy = c1 * ey + fy, wz = c2 * ez + fz;
    if (wx != wx || wy != wy || wz != wz) {
        /* huge finite input: the two terms overflowed with opposite signs (inf - inf) */
        wx = overflow_safe_sum(c0, p[0], pd[0], v[0], vd[0]);
        wy = overflow_safe_sum(c1, p[1], pd[1], v[1], vd[1]);
        wz = overflow_safe_sum(c2, p[2], pd[2], v[2], vd[2]);
    }
    sigma_cyl(&wx, &wy, &wz, k[K_B_XY], k[K_B_Z]);
    double ox = k[K_KA0] * fx + k[K_KB0] * wx, oy = k[K_KA1] * fy + k[K_KB1] * wy,
           oz = k[K_KA2] * fz + k[K_KB2] * wz;
    sigma_cyl(&ox, &oy, &oz, k[K_A_XY], k[K_A_Z]);
    double m = k[K_MASS];
    out[0] = -m * k[K_KT0] * ox;
    out[1] = -m * k[K_KT1] * oy;
    out[2] = m * k[K_GRAV] - m * k[K_KT2] * oz;
}

/* -- the estimator (control/hover_thrust.py, ControlStep._update_hover_estimate) ------------- */

static int zero_division(void) {
    PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
    return -1;
}

/* HoverThrustEstimator.update; -1 with an error set where the Python would raise */
static int est_update(Law *L, double tu, double a, double dt) {
    const double *k = L->k;
    if (!(isfinite(tu) && isfinite(a) && isfinite(dt))) return 0;
    if (dt <= 0.0) return 0;
    L->var += k[K_E_Q2] * dt;
    L->var = py_min(L->var, 0.25);
    if (tu < k[K_E_MIN_UP]) return 0;
    double g = k[K_E_G], h = L->h;
    if (h == 0.0) return zero_division();
    double predicted = g * (tu / h - 1.0);
    double hh = h * h;
    if (hh == 0.0) return zero_division();
    double jac = -g * tu / hh;
    double innov = a - predicted;
    double s = jac * jac * L->var + L->accel_var;
    double gs = k[K_E_GATE2] * s;
    if (gs == 0.0) return zero_division();
    double ratio = innov * innov / gs;
    L->innov = innov;
    L->ratio = ratio;
    double alpha = py_min(1.0, dt / k[K_E_TAU]);
    double resid_var = py_min(innov * innov, k[K_E_GATE2] * s) - jac * jac * L->var;
    double floor_ = 1e-4;
    L->accel_var = py_max(floor_, L->accel_var + alpha * (py_max(resid_var, floor_) - L->accel_var));
    if (ratio > 1.0) {
        L->rejected += 1;
        return 0;
    }
    if (s == 0.0) return zero_division();
    double kk = L->var * jac / s;
    L->h = py_min(k[K_E_MAX], py_max(k[K_E_MIN], h + kk * innov));
    L->var = py_max(1e-10, (1.0 - kk * jac) * L->var);
    L->accepted += 1;
    return 0;
}

static inline double body_z_up(const double *q) { return 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]); }

static int hover_estimate(Law *L, double now, const double *p, double vz, const double *q) {
    const double *k = L->k;
    int had = L->est_has_t;
    double t_prev = L->est_t;
    L->est_t = now;
    L->est_has_t = 1;
    double dt = had ? now - t_prev : 0.0;
    double height = p[2] - L->ground_z;
    int airborne = height > k[K_GROUND_ALT];
    int ph = L->phase;
    int flying = ph == PH_TAKEOFF || ph == PH_TRACK || ph == PH_HOLD || (ph == PH_LAND && !L->touchdown);
    if (!(0.0 < dt && dt <= k[K_EST_GAP]) || !flying || L->last_thrust <= 0.0) {
        L->est_vz = vz;
        L->est_accel = 0.0;
        L->est_thrust_up = L->last_thrust * body_z_up(q);
        return 0;
    }
    double thrust_up = L->last_thrust * body_z_up(q);
    double accel = (vz - L->est_vz) / dt;
    L->est_vz = vz;
    double kf = dt / (dt + k[K_FILTER_C]);
    L->est_accel += kf * (accel - L->est_accel);
    L->est_thrust_up += kf * (thrust_up - L->est_thrust_up);
    if (airborne) return est_update(L, L->est_thrust_up, L->est_accel, dt);
    if (ph == PH_TAKEOFF) {
        double ramp = k[K_LIFTOFF], ramp_s = now - L->t0;
        double z_ref = py_min(k[K_ALT], L->az + k[K_TAKEOFF_RATE] * ramp_s);
        if (ramp > 0.0 && z_ref - p[2] > k[K_GROUND_ALT]) L->h = py_min(k[K_E_MAX], L->h + ramp * dt);
    }
    return 0;
}

/* -- inputs ---------------------------------------------------------------------------------- */

/* n floats from a tuple of floats or a 1-D float64 buffer of exactly n (at least n when
 * at_least): 1 taken, 0 not this shape (the pure code decides), -1 error */
static int take_vec(PyObject *o, double *out, Py_ssize_t n, int at_least) {
    if (PyTuple_CheckExact(o)) {
        Py_ssize_t m = PyTuple_GET_SIZE(o);
        if (at_least ? m < n : m != n) return 0;
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *x = PyTuple_GET_ITEM(o, i);
            if (!PyFloat_CheckExact(x)) return 0;
            out[i] = PyFloat_AS_DOUBLE(x);
        }
        return 1;
    }
    if (!PyObject_CheckBuffer(o) || PyUnicode_Check(o) || PyBytes_Check(o) || PyByteArray_Check(o)) return 0;
    Py_buffer view;
    if (PyObject_GetBuffer(o, &view, PyBUF_ND | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = view.ndim == 1 && view.itemsize == 8 && view.format && strcmp(view.format, "d") == 0 &&
             (at_least ? view.shape[0] >= n : view.shape[0] == n);
    if (ok) memcpy(out, view.buf, (size_t)n * sizeof(double));
    PyBuffer_Release(&view);
    return ok;
}

/* -- the result ------------------------------------------------------------------------------ */

static PyObject *tuple3(const double *v) {
    PyObject *t = PyTuple_New(3);
    if (!t) return NULL;
    for (int i = 0; i < 3; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (!x) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, x);
    }
    return t;
}

/* a Setpoint with these fields, as its generated __init__ would fill it */
static PyObject *make_setpoint(Law *L, double roll, double pitch, double yaw_ned, double thrust, const double *ref,
                               const double *vref, double yaw_ref, const double *force, PyObject *note,
                               double hover, double ratio) {
    PyTypeObject *tp = (PyTypeObject *)L->setpoint_type;
    PyObject *empty = PyTuple_New(0);
    if (!empty) return NULL;
    PyObject *sp = tp->tp_new(tp, empty, NULL);
    Py_DECREF(empty);
    if (!sp) return NULL;
    PyObject *vals[11] = {PyFloat_FromDouble(roll), PyFloat_FromDouble(pitch), PyFloat_FromDouble(yaw_ned),
                          PyFloat_FromDouble(thrust), tuple3(ref), tuple3(vref), PyFloat_FromDouble(yaw_ref),
                          tuple3(force), note, PyFloat_FromDouble(hover), PyFloat_FromDouble(ratio)};
    Py_INCREF(note);
    int bad = 0;
    for (int i = 0; i < 11; i++) {
        if (!vals[i] || (!bad && PyObject_GenericSetAttr(sp, s_fields[i], vals[i]) < 0)) bad = 1;
    }
    for (int i = 0; i < 11; i++) Py_XDECREF(vals[i]);
    if (bad) {
        Py_DECREF(sp);
        return NULL;
    }
    return sp;
}

static inline double hover_now(const Law *L) { return L->k[K_EST_ON] != 0.0 ? L->h : L->k[K_HOVER_CFG]; }

static PyObject *idle_sp(Law *L, const double *p, double yaw, PyObject *note) {
    double qz[4] = {cos(0.5 * yaw), 0.0, 0.0, sin(0.5 * yaw)}, r, pi, y;
    euler_ned_deg(qz, &r, &pi, &y);
    double thrust = L->k[K_CLIMB] != 0.0 ? 0.0 : L->k[K_IDLE_THRUST];
    L->last_thrust = 0.0;
    static const double zero[3] = {0.0, 0.0, 0.0};
    return make_setpoint(L, r, pi, y, thrust, p, zero, yaw, zero, note, hover_now(L), 0.0);
}

static PyObject *track_sp(Law *L, const double *p, const double *v, const double *pd, const double *vd_in,
                          double yaw, int note_kind) {
    const double *k = L->k;
    double pdc[3], vd[3] = {vd_in[0], vd_in[1], vd_in[2]};
    int changed = 0;
    for (int i = 0; i < 3; i++) {
        /* min(max(x, lo), hi): the result is the input itself unless a bound was taken */
        double x = pd[i], lo = k[K_LO0 + i], hi = k[K_HI0 + i];
        int took_lo = lo > x;
        double m = took_lo ? lo : x;
        int took_hi = hi < m;
        pdc[i] = took_hi ? hi : m;
        changed |= took_lo || took_hi;
    }
    if (changed) {
        for (int i = 0; i < 3; i++)
            if (pdc[i] != pd[i]) vd[i] = 0.0;
    }
    PyObject *note = note_kind == 1   ? (changed ? s_lost_clipped : s_lost)
                     : note_kind == 2 ? (changed ? s_stale_clipped : s_stale)
                                      : (changed ? s_clipped : s_empty);
    double f[3], qd[4], r, pi, y, thrust;
    force_xyz(L, p, v, pdc, vd, f);
    double hover = hover_now(L);
    attitude_reference(f, yaw, qd);
    euler_ned_deg(qd, &r, &pi, &y);
    if (k[K_CLIMB] != 0.0) {
        double e_z = p[2] - pdc[2];
        double b = k[K_B_Z];
        double vz_cmd = vd[2] - py_max(-b, py_min(b, k[K_KTKA2] * e_z));
        thrust = py_min(1.0, py_max(0.0, 0.5 + 0.5 * vz_cmd / k[K_CLIMB_MAX]));
    } else {
        double a = sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) / k[K_MASS];
        double t = a * hover / k[K_GRAV];
        thrust = py_min(1.0, py_max(0.0, t));
    }
    L->last_thrust = thrust;
    return make_setpoint(L, r, pi, y, thrust, pdc, vd, yaw, f, note, hover, k[K_EST_ON] != 0.0 ? L->ratio : 0.0);
}

/* -- the tick -------------------------------------------------------------------------------- */

static PyObject *call_fallback(Law *L, PyObject *const *args, size_t nargsf, PyObject *kwnames) {
    return PyObject_Vectorcall(L->fallback, args, nargsf, kwnames);
}

static PyObject *Law_tick(Law *L, PyObject *const *args, Py_ssize_t nargsf, PyObject *kwnames) {
    Py_ssize_t npos = PyVectorcall_NARGS(nargsf);
    PyObject *a[7] = {NULL, NULL, NULL, NULL, Py_None, Py_False, Py_None};
    if (!L->configured) {
        PyErr_SetString(PyExc_RuntimeError, "Law.tick before configure");
        return NULL;
    }
    if (npos > 7) return call_fallback(L, args, nargsf, kwnames);
    for (Py_ssize_t i = 0; i < npos; i++) a[i] = args[i];
    if (kwnames) {
        Py_ssize_t nk = PyTuple_GET_SIZE(kwnames);
        for (Py_ssize_t j = 0; j < nk; j++) {
            PyObject *name = PyTuple_GET_ITEM(kwnames, j);
            int found = -1;
            for (int i = 0; i < 7; i++) {
                if (name == s_kwnames[i] || PyUnicode_Compare(name, s_kwnames[i]) == 0) {
                    found = i;
                    break;
                }
            }
            if (PyErr_Occurred()) PyErr_Clear();
            if (found < npos) return call_fallback(L, args, nargsf, kwnames); /* unknown or given twice */
            a[found] = args[npos + j];
        }
    }
    for (int i = 0; i < 4; i++)
        if (!a[i]) return call_fallback(L, args, nargsf, kwnames); /* missing: the pure error */

    /* every input is read before any state changes: what this path does not take, the pure
     * step gets from the same state */
    const double *k = L->k;
    double p[3], v[3], q[4], tg[2], pd[3], vdp[3];
    if (!PyFloat_CheckExact(a[0])) return call_fallback(L, args, nargsf, kwnames);
    double now = PyFloat_AS_DOUBLE(a[0]);
    int r;
    if ((r = take_vec(a[1], p, 3, 0)) != 1 || (r = take_vec(a[2], v, 3, 0)) != 1 ||
        (r = take_vec(a[3], q, 4, 0)) != 1)
        return call_fallback(L, args, nargsf, kwnames);
    int has_target = a[4] != Py_None;
    if (has_target && take_vec(a[4], tg, 2, 1) != 1) return call_fallback(L, args, nargsf, kwnames);
    int ph = L->phase;
    if (ph < PH_IDLE || ph > PH_LAND) return call_fallback(L, args, nargsf, kwnames);
    if (ph != PH_IDLE && !L->anchor_ok) return call_fallback(L, args, nargsf, kwnames);
    if (ph == PH_LAND && isinf(L->yaw_hold)) return call_fallback(L, args, nargsf, kwnames);
    int fresh_plan = 0, target_fresh = 0;
    if (ph == PH_TRACK) {
        if (a[5] == Py_True)
            target_fresh = 1;
        else if (a[5] != Py_False)
            return call_fallback(L, args, nargsf, kwnames);
        if (a[6] != Py_None) {
            PyObject *ts = PyObject_GetAttr(a[6], s_t_s);
            if (!ts) {
                PyErr_Clear();
                return call_fallback(L, args, nargsf, kwnames);
            }
            int is_f = PyFloat_CheckExact(ts);
            double t_s = is_f ? PyFloat_AS_DOUBLE(ts) : 0.0;
            Py_DECREF(ts);
            if (!is_f) return call_fallback(L, args, nargsf, kwnames);
            fresh_plan = now - t_s <= k[K_PLAN_TIMEOUT];
        }
        if (fresh_plan && target_fresh) {
            PyObject *o = PyObject_GetAttr(a[6], s_p_d_m);
            int ok = o && take_vec(o, pd, 3, 0) == 1;
            Py_XDECREF(o);
            if (ok) {
                o = PyObject_GetAttr(a[6], s_v_d_m_s);
                ok = o && take_vec(o, vdp, 3, 0) == 1;
                Py_XDECREF(o);
            }
            if (!ok) {
                PyErr_Clear();
                return call_fallback(L, args, nargsf, kwnames);
            }
        }
    }

    /* velocity lag compensation (VelocityLagCompensator.update_xyz) */
    double vc[3];
    double tau = k[K_TAU];
    if (tau <= 0) {
        vc[0] = v[0];
        vc[1] = v[1];
        vc[2] = v[2];
    } else {
        double nx = 2.0 * (q[1] * q[3] + q[0] * q[2]), ny = 2.0 * (q[2] * q[3] - q[0] * q[1]), nz = body_z_up(q);
        double tax = 0.0, tay = 0.0;
        if (!(nz < k[K_MIN_AXIS_Z])) {
            tax = k[K_COMP_G] * nx / nz;
            tay = k[K_COMP_G] * ny / nz;
        }
        double gap = now - L->comp_t;
        if (!L->comp_has_t || !(0.0 <= gap && gap <= k[K_COMP_GAP])) {
            L->acc_x = tax;
            L->acc_y = tay;
        } else {
            double kk = gap / (tau + gap);
            double lx = L->acc_x, ly = L->acc_y;
            L->acc_x = lx + kk * (tax - lx);
            L->acc_y = ly + kk * (tay - ly);
        }
        L->comp_t = now;
        L->comp_has_t = 1;
        vc[0] = v[0] + tau * L->acc_x;
        vc[1] = v[1] + tau * L->acc_y;
        vc[2] = v[2];
    }
    double roll_, pitch_, yaw_now;
    euler_zyx(q, &roll_, &pitch_, &yaw_now);
    double face = yaw_now;
    if (has_target) {
        double dx = tg[0] - p[0], dy = tg[1] - p[1];
        if (!(py_hypot(dx, dy) < 1e-2)) face = py_atan2(dy, dx);
    }
    double dt = py_max(0.0, now - L->t0);
    if (k[K_EST_ON] != 0.0 && hover_estimate(L, now, p, v[2], q) < 0) return NULL;

    static const double zero[3] = {0.0, 0.0, 0.0};
    double pdr[3], vdr[3];
    switch (ph) {
        case PH_IDLE:
            return idle_sp(L, p, yaw_now, s_idle);
        case PH_TAKEOFF: {
            double z1 = k[K_ALT], rate = k[K_TAKEOFF_RATE];
            double z = py_min(z1, L->az + rate * dt);
            pdr[0] = L->ax;
            pdr[1] = L->ay;
            pdr[2] = z;
            vdr[0] = vdr[1] = 0.0;
            vdr[2] = z < z1 ? rate : 0.0;
            return track_sp(L, p, vc, pdr, vdr, face, 0);
        }
        case PH_TRACK: {
            if (fresh_plan && target_fresh) {
                L->holding = 0;
                return track_sp(L, p, vc, pd, vdp, face, 0);
            }
            if (!L->holding) {
                L->holding = 1;
                L->ax = p[0];
                L->ay = p[1];
                L->az = k[K_ALT];
                L->anchor_dirty = 1;
            }
            pdr[0] = L->ax;
            pdr[1] = L->ay;
            pdr[2] = L->az;
            return track_sp(L, p, vc, pdr, zero, face, target_fresh ? 2 : 1);
        }
        case PH_HOLD:
            pdr[0] = L->ax;
            pdr[1] = L->ay;
            pdr[2] = L->az;
            return track_sp(L, p, vc, pdr, zero, face, 0);
        default: { /* PH_LAND */
            double rate = k[K_LANDING_RATE];
            double z_floor = L->ground_z - k[K_LAND_BELOW];
            double z = py_max(z_floor, L->az - rate * dt);
            double vz = z > z_floor ? -rate : 0.0;
            if (p[2] - L->ground_z < k[K_GROUND_ALT]) L->touchdown = 1;
            if (L->touchdown) return idle_sp(L, p, L->yaw_hold, s_touchdown);
            pdr[0] = L->ax;
            pdr[1] = L->ay;
            pdr[2] = z;
            vdr[0] = vdr[1] = 0.0;
            vdr[2] = vz;
            return track_sp(L, p, vc, pdr, vdr, L->yaw_hold, 0);
        }
    }
}

/* -- the type -------------------------------------------------------------------------------- */

static PyObject *Law_configure(Law *L, PyObject *args) {
    PyObject *tp, *consts, *fallback;
    if (!PyArg_ParseTuple(args, "O!OO:configure", &PyType_Type, &tp, &consts, &fallback)) return NULL;
    PyObject *seq = PySequence_Fast(consts, "configure: constants must be a sequence");
    if (!seq) return NULL;
    if (PySequence_Fast_GET_SIZE(seq) != K_COUNT) {
        PyErr_Format(PyExc_ValueError, "configure: %d constants expected, got %zd", K_COUNT,
                     PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return NULL;
    }
    for (int i = 0; i < K_COUNT; i++) {
        double x = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (x == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return NULL;
        }
        L->k[i] = x;
    }
    Py_DECREF(seq);
    Py_INCREF(tp);
    Py_XSETREF(L->setpoint_type, tp);
    Py_INCREF(fallback);
    Py_XSETREF(L->fallback, fallback);
    L->configured = 1;
    Py_RETURN_NONE;
}

static int Law_traverse(Law *L, visitproc visit, void *arg) {
    Py_VISIT(L->setpoint_type);
    Py_VISIT(L->fallback);
    return 0;
}

static int Law_clear(Law *L) {
    Py_CLEAR(L->setpoint_type);
    Py_CLEAR(L->fallback);
    L->configured = 0;
    return 0;
}

static void Law_dealloc(Law *L) {
    PyObject_GC_UnTrack(L);
    Law_clear(L);
    Py_TYPE(L)->tp_free((PyObject *)L);
}

static PyObject *Law_new(PyTypeObject *type, PyObject *args, PyObject *kw) {
    Law *L = (Law *)type->tp_alloc(type, 0); /* zeroed */
    if (L) L->phase = -1;
    return (PyObject *)L;
}

#define DBL(name, field) {name, T_DOUBLE, offsetof(Law, field), 0, NULL}
#define BOOL(name, field) {name, T_BOOL, offsetof(Law, field), 0, NULL}
static PyMemberDef Law_members[] = {
    {"phase", T_INT, offsetof(Law, phase), 0, "phase code (control_step._PHASE_CODES), -1 unknown"},
    DBL("t0", t0),
    DBL("ax", ax),
    DBL("ay", ay),
    DBL("az", az),
    DBL("ground_z", ground_z),
    DBL("yaw_hold", yaw_hold),
    BOOL("anchor_ok", anchor_ok),
    BOOL("anchor_dirty", anchor_dirty),
    BOOL("touchdown", touchdown),
    BOOL("holding", holding),
    DBL("acc_x", acc_x),
    DBL("acc_y", acc_y),
    DBL("comp_t", comp_t),
    BOOL("comp_has_t", comp_has_t),
    DBL("last_thrust", last_thrust),
    DBL("est_t", est_t),
    BOOL("est_has_t", est_has_t),
    DBL("est_vz", est_vz),
    DBL("est_accel", est_accel),
    DBL("est_thrust_up", est_thrust_up),
    DBL("h", h),
    DBL("var", var),
    DBL("accel_var", accel_var),
    DBL("innov", innov),
    DBL("ratio", ratio),
    {"accepted", T_LONGLONG, offsetof(Law, accepted), 0, NULL},
    {"rejected", T_LONGLONG, offsetof(Law, rejected), 0, NULL},
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Law_methods[] = {
    {"configure", (PyCFunction)Law_configure, METH_VARARGS,
     "configure(setpoint_type, constants, fallback): the constants in the module's order."},
    {"tick", (PyCFunction)(void (*)(void))Law_tick, METH_FASTCALL | METH_KEYWORDS,
     "tick(now_s, p_m, v_m_s, q, target_p_m=None, target_fresh=False, plan=None) -> Setpoint"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LawType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "flightd.control._law_c.Law",
    .tp_basicsize = sizeof(Law),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "Constants and state of one vehicle's control law (see the module source).",
    .tp_new = Law_new,
    .tp_dealloc = (destructor)Law_dealloc,
    .tp_traverse = (traverseproc)Law_traverse,
    .tp_clear = (inquiry)Law_clear,
    .tp_members = Law_members,
    .tp_methods = Law_methods,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_law_c", "Compiled control law of flightd.", -1,
                                    NULL};

static int intern(PyObject **dst, const char *s) {
    *dst = PyUnicode_InternFromString(s);
    return *dst ? 0 : -1;
}

PyMODINIT_FUNC PyInit__law_c(void) {
    static const char *fields[11] = {"roll_deg",  "pitch_deg",        "yaw_deg",     "thrust_norm",
                                     "reference_m", "velocity_ref_m_s", "yaw_ref_rad", "force_n",
                                     "note",      "hover_thrust_norm", "hover_test_ratio"};
    static const char *kw[7] = {"now_s", "p_m", "v_m_s", "q", "target_p_m", "target_fresh", "plan"};
    for (int i = 0; i < 11; i++)
        if (intern(&s_fields[i], fields[i]) < 0) return NULL;
    for (int i = 0; i < 7; i++)
        if (intern(&s_kwnames[i], kw[i]) < 0) return NULL;
    if (intern(&s_t_s, "t_s") < 0 || intern(&s_p_d_m, "p_d_m") < 0 || intern(&s_v_d_m_s, "v_d_m_s") < 0 ||
        intern(&s_idle, "idle") < 0 || intern(&s_touchdown, "touchdown") < 0 || intern(&s_empty, "") < 0 ||
        intern(&s_lost, "target lost: holding") < 0 || intern(&s_stale, "plan stale: holding") < 0 ||
        intern(&s_clipped, "reference clipped to geofence") < 0 ||
        intern(&s_lost_clipped, "target lost: holding; reference clipped to geofence") < 0 ||
        intern(&s_stale_clipped, "plan stale: holding; reference clipped to geofence") < 0)
        return NULL;
    Q_NED_ENU[1] = Q_NED_ENU[2] = 1.0 / sqrt(2.0);
    PyObject *math = PyImport_ImportModule("math");
    if (!math) return NULL;
    math_hypot = PyObject_GetAttrString(math, "hypot");
    Py_DECREF(math);
    if (!math_hypot) return NULL;
    if (PyType_Ready(&LawType) < 0) return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (!mod) return NULL;
    Py_INCREF(&LawType);
    /* control_step.py uses only a build of its own API (a stale build of an older source is skipped) */
    if (PyModule_AddObject(mod, "Law", (PyObject *)&LawType) < 0 || PyModule_AddIntConstant(mod, "API", 1) < 0 ||
        PyModule_AddIntConstant(mod, "N_CONSTANTS", K_COUNT) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
