/*
 * Compiled setpoint path of the control tick (optional extension, built by setup.py): the
 * usual setpoint's last check, the timing rings' store and the usual tick's setpoint as a
 * whole. Runs on the control thread (a Ring's values are read on any).
 *
 * setpoint_ok(sp, max_tilt_deg) -> bool. True only where setpoint_problem(sp.roll_deg,
 * sp.pitch_deg, sp.yaw_deg, sp.thrust_norm, max_tilt_deg) returns "": every field an exact float,
 * finite, the thrust within 0..1 and the total tilt within the bound. False for anything else
 * (a problem, or an input this path does not take): the caller then asks the pure check, which
 * gives the verdict and its reason. So a False never changes what the gate does, and a True is
 * held to the pure check by tests (tests/test_gate_compiled.py).
 *
 * The tilt is the pure tilt_deg's arithmetic operation for operation (math.radians and
 * math.degrees by their constants, quaternion.from_euler_zyx_wxyz, quaternion.body_z_wxyz,
 * math.atan2 of finite values, math.sqrt), so the comparison with the bound sees the same bits.
 * tilt_deg(roll, pitch, yaw) gives it for the tests (floats only).
 *
 * Ring(n): flightd.vehicle.timing.PyRing's store, the last n floats appended (n >= 1) in a
 * buffer of its own: append(v) from one thread, count and n read-only, the buffer exported
 * read-only (format "d", n items) for timing.CRing.values to read without converting a Python
 * float. append takes a float or an int as the pure ring's NumPy array does (float(v));
 * anything else it hands to the subclass's _other(v), which stores it the pure way first.
 *
 * fly(loop, now, recv) -> bool: flightd.vehicle.control_loop.ControlLoop._setpoint for the usual
 * tick, on the loop's own objects: no phase request, the gate open with its compiled check,
 * own mocap fresh and inside the geofence (safety.evaluate's verdict without its object), the
 * tracks' values floats. Anything else returns False before anything changed, and the Python
 * method does the tick. The usual tick does what the Python does, in its order: target_lost,
 * the law (loop.step.step, compiled or not), the gate (Gate.send: the check here, then
 * send_lock, the flag, MAVSDK's send_attitude; a setpoint the check does not pass goes to
 * Gate.send itself, a refused send to Gate._send_failed), the timing rings, last_setpoint and
 * the recorder's record_setpoint, each error raised as the Python raises it.
 * The module's API constant (1) names this interface.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <structmember.h>

/* CPython's mathmodule.c constants of math.radians / math.degrees */
static const double DEG_TO_RAD = 3.14159265358979323846 / 180.0;
static const double RAD_TO_DEG = 180.0 / 3.14159265358979323846;

static PyObject *s_roll, *s_pitch, *s_yaw, *s_thrust;

/* safety.tilt_deg on finite doubles (the caller checked them) */
static double tilt_deg(double roll_deg, double pitch_deg, double yaw_deg) {
    double r = roll_deg * DEG_TO_RAD, p = pitch_deg * DEG_TO_RAD, y = yaw_deg * DEG_TO_RAD;
    double cr = cos(0.5 * r), sr = sin(0.5 * r);
    double cp = cos(0.5 * p), sp = sin(0.5 * p);
    double cy = cos(0.5 * y), sy = sin(0.5 * y);
    double w = cr * cp * cy + sr * sp * sy;
    double x = sr * cp * cy - cr * sp * sy;
    double yq = cr * sp * cy + sr * cp * sy;
    double z = cr * cp * sy - sr * sp * cy;
    double bx = 2.0 * (x * z + w * yq);
    double by = 2.0 * (yq * z - w * x);
    double bz = 1.0 - 2.0 * (x * x + yq * yq);
    /* finite bx, by, bz and a non-negative first argument: math.atan2 is the C library's here */
    return atan2(sqrt(bx * bx + by * by), bz) * RAD_TO_DEG;
}

/* 1: the field is an exact float (its value in *out); 0: not (or no such attribute) */
static int take_field(PyObject *sp, PyObject *name, double *out) {
    PyObject *v = PyObject_GetAttr(sp, name);
    if (!v) {
        PyErr_Clear();
        return 0;
    }
    int ok = PyFloat_CheckExact(v);
    if (ok) *out = PyFloat_AS_DOUBLE(v);
    Py_DECREF(v);
    return ok;
}

/* setpoint_problem's "" for exact floats (finite, thrust in 0..1, tilt within the bound) */
static int check_values(double roll, double pitch, double yaw, double thrust, double max_tilt) {
    if (!(isfinite(roll) && isfinite(pitch) && isfinite(yaw) && isfinite(thrust))) return 0;
    if (!(0.0 <= thrust && thrust <= 1.0)) return 0;
    /* the pure check's `tilt > max_tilt_deg + 1e-6` refuses; NaN bound: never refuses there */
    return !(tilt_deg(roll, pitch, yaw) > max_tilt + 1e-6);
}

/* the four fields the gate checks, as exact floats: 1, else 0 */
static int take_fields(PyObject *sp, double *v) {
    return take_field(sp, s_roll, &v[0]) && take_field(sp, s_pitch, &v[1]) && take_field(sp, s_yaw, &v[2]) &&
           take_field(sp, s_thrust, &v[3]);
}

static PyObject *setpoint_ok(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "setpoint_ok(sp, max_tilt_deg)");
        return NULL;
    }
    double v[4];
    PyObject *sp = args[0], *bound = args[1];
    if (!PyFloat_CheckExact(bound) || !take_fields(sp, v)) Py_RETURN_FALSE;
    return PyBool_FromLong(check_values(v[0], v[1], v[2], v[3], PyFloat_AS_DOUBLE(bound)));
}

static PyObject *py_tilt_deg(PyObject *mod, PyObject *args) {
    (void)mod;
    double r, p, y;
    if (!PyArg_ParseTuple(args, "ddd:tilt_deg", &r, &p, &y)) return NULL;
    if (!(isfinite(r) && isfinite(p) && isfinite(y))) {
        PyErr_SetString(PyExc_ValueError, "tilt_deg: finite angles only");
        return NULL;
    }
    return PyFloat_FromDouble(tilt_deg(r, p, y));
}

/* -- Ring ------------------------------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    double *buf;
    Py_ssize_t n;
    long long count;
} Ring;

static PyObject *Ring_new(PyTypeObject *type, PyObject *args, PyObject *kw) {
    Py_ssize_t n;
    if (kw && PyDict_GET_SIZE(kw)) {
        PyErr_SetString(PyExc_TypeError, "Ring(n) takes no keywords");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "n:Ring", &n)) return NULL;
    if (n < 1 || n > PY_SSIZE_T_MAX / (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "Ring(n): n >= 1");
        return NULL;
    }
    Ring *r = (Ring *)type->tp_alloc(type, 0);
    if (!r) return NULL;
    r->buf = PyMem_Calloc((size_t)n, sizeof(double));
    if (!r->buf) {
        Py_DECREF(r);
        return PyErr_NoMemory();
    }
    r->n = n;
    return (PyObject *)r;
}

static int Ring_init(PyObject *self, PyObject *args, PyObject *kw) {
    (void)self, (void)args, (void)kw;
    return 0; /* everything is done in tp_new; a subclass's __init__ may take the same n */
}

static void Ring_dealloc(Ring *r) {
    PyMem_Free(r->buf);
    Py_TYPE(r)->tp_free((PyObject *)r);
}

static PyObject *s_other;

static PyObject *Ring_append(Ring *r, PyObject *v) {
    double x;
    if (PyFloat_CheckExact(v)) {
        x = PyFloat_AS_DOUBLE(v);
    } else if (PyLong_CheckExact(v) || PyBool_Check(v)) {
        x = PyLong_AsDouble(v); /* float(v), as the array's item assignment converts it */
        if (x == -1.0 && PyErr_Occurred()) return NULL;
    } else {
        /* anything else the way the pure ring's array takes it: the subclass's _other(v) */
        PyObject *f = PyObject_CallMethodOneArg((PyObject *)r, s_other, v);
        if (!f) return NULL;
        if (!PyFloat_CheckExact(f)) {
            Py_DECREF(f);
            PyErr_SetString(PyExc_TypeError, "Ring._other must return a float");
            return NULL;
        }
        x = PyFloat_AS_DOUBLE(f);
        Py_DECREF(f);
    }
    r->buf[r->count % r->n] = x;
    r->count++;
    Py_RETURN_NONE;
}

static Py_ssize_t Ring_len(Ring *r) { return r->count < r->n ? (Py_ssize_t)r->count : r->n; }

static int Ring_getbuffer(Ring *r, Py_buffer *view, int flags) {
    if (flags & PyBUF_WRITABLE) {
        PyErr_SetString(PyExc_BufferError, "Ring: read-only buffer");
        return -1;
    }
    if (PyBuffer_FillInfo(view, (PyObject *)r, r->buf, r->n * (Py_ssize_t)sizeof(double), 1, flags) < 0) return -1;
    if (flags & PyBUF_FORMAT) view->format = "d";
    if (flags & PyBUF_ND) {
        view->ndim = 1;
        view->shape = &r->n;
        view->itemsize = sizeof(double);
    }
    return 0;
}

static PyBufferProcs Ring_as_buffer = {(getbufferproc)Ring_getbuffer, NULL};
static PySequenceMethods Ring_as_sequence = {.sq_length = (lenfunc)Ring_len};

static PyMemberDef Ring_members[] = {
    {"count", T_LONGLONG, offsetof(Ring, count), READONLY, "floats appended so far"},
    {"n", T_PYSSIZET, offsetof(Ring, n), READONLY, "floats kept"},
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Ring_methods[] = {
    {"append", (PyCFunction)Ring_append, METH_O, "append(v): keep float(v), the oldest out once full"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject RingType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "flightd.vehicle._step_c.Ring",
    .tp_basicsize = sizeof(Ring),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_doc = "Ring(n): the last n floats appended (see the module docstring).",
    .tp_new = Ring_new,
    .tp_init = Ring_init,
    .tp_dealloc = (destructor)Ring_dealloc,
    .tp_as_buffer = &Ring_as_buffer,
    .tp_as_sequence = &Ring_as_sequence,
    .tp_members = Ring_members,
    .tp_methods = Ring_methods,
};

/* -- the usual setpoint of a tick: ControlLoop._setpoint ----------------------------------------- */

static PyObject *s_append, *s_phase_request, *s_gate, *s_commanding, *s_setpoint_ok, *s_self_track,
    *s_target_track, *s_snapshot, *s_received_s, *s_step, *s_fence, *s_lo, *s_hi, *s_cfg, *s_safety,
    *s_mocap_timeout, *s_target_timeout, *s_target_lost, *s_plan, *s_max_tilt, *s_link, *s_send_lock,
    *s_acquire, *s_release, *s_send_attitude, *s_send, *s_send_failed, *s_timing, *s_latencies, *s_data_age,
    *s_last_setpoint, *s_recorder, *s_record_setpoint, *s_phase;
static PyObject *time_mod, *s_monotonic, *s_time_ns;

/* a 3-tuple of exact floats into out: 1, else 0 */
static int floats3(PyObject *t, double *out) {
    if (!PyTuple_CheckExact(t) || PyTuple_GET_SIZE(t) != 3) return 0;
    for (int i = 0; i < 3; i++) {
        PyObject *x = PyTuple_GET_ITEM(t, i);
        if (!PyFloat_CheckExact(x)) return 0;
        out[i] = PyFloat_AS_DOUBLE(x);
    }
    return 1;
}

/* getattr for the read-only part: the new reference, or NULL with the error cleared */
static PyObject *peek(PyObject *o, PyObject *name) {
    PyObject *v = PyObject_GetAttr(o, name);
    if (!v) PyErr_Clear();
    return v;
}

/* an exact float attribute, read-only part: 1 (its value in *v), else 0 */
static int peek_float(PyObject *o, PyObject *name, double *v) {
    PyObject *x = peek(o, name);
    if (!x) return 0;
    int ok = PyFloat_CheckExact(x);
    if (ok) *v = PyFloat_AS_DOUBLE(x);
    Py_DECREF(x);
    return ok;
}

/* ring.append(v): the compiled store directly, any other ring by its method; -1 error */
static int ring_append(PyObject *ring, PyObject *v) {
    if (PyObject_TypeCheck(ring, &RingType) && PyFloat_CheckExact(v)) {
        Ring *r = (Ring *)ring;
        r->buf[r->count % r->n] = PyFloat_AS_DOUBLE(v);
        r->count++;
        return 0;
    }
    PyObject *res = PyObject_CallMethodOneArg(ring, s_append, v);
    Py_XDECREF(res);
    return res ? 0 : -1;
}

/* timing.<name>.append(t_sent - t): -1 error */
static int record_since(PyObject *timing, PyObject *name, PyObject *t_sent, PyObject *t) {
    PyObject *ring = PyObject_GetAttr(timing, name);
    if (!ring) return -1;
    PyObject *d = PyNumber_Subtract(t_sent, t);
    int r = d ? ring_append(ring, d) : -1;
    Py_XDECREF(d);
    Py_DECREF(ring);
    return r;
}

/* lock.release(), keeping an error in flight (a release that fails replaces it) */
static int release(PyObject *lock) {
    PyObject *type, *value, *tb;
    PyErr_Fetch(&type, &value, &tb);
    PyObject *r = PyObject_CallMethodNoArgs(lock, s_release);
    if (!r) {
        Py_XDECREF(type);
        Py_XDECREF(value);
        Py_XDECREF(tb);
        return -1;
    }
    Py_DECREF(r);
    PyErr_Restore(type, value, tb);
    return type ? -1 : 0;
}

/* Gate.send(sp): 1 sent, 0 not, -1 error. A setpoint the compiled check does not pass goes to
 * Gate.send itself (the reference judges it: trips, or sends what only it takes). */
static int gate_send(PyObject *gate, PyObject *sp, double max_tilt) {
    double v[4];
    if (!take_fields(sp, v) || !check_values(v[0], v[1], v[2], v[3], max_tilt)) {
        PyObject *r = PyObject_CallMethodOneArg(gate, s_send, sp);
        if (!r) return -1;
        int t = PyObject_IsTrue(r);
        Py_DECREF(r);
        return t;
    }
    PyObject *link = PyObject_GetAttr(gate, s_link);
    if (!link) return -1;
    PyObject *lock = PyObject_GetAttr(gate, s_send_lock);
    if (!lock) {
        Py_DECREF(link);
        return -1;
    }
    int sent = -1;
    PyObject *r = PyObject_CallMethodNoArgs(lock, s_acquire);
    if (!r) goto out;
    Py_DECREF(r);
    PyObject *cmd = PyObject_GetAttr(gate, s_commanding);
    int commanding = cmd ? PyObject_IsTrue(cmd) : -1;
    Py_XDECREF(cmd);
    if (commanding == 0) {
        sent = 0;
    } else if (commanding > 0) {
        PyObject *args[5] = {link, NULL, NULL, NULL, NULL};
        int made = 1;
        for (int i = 0; i < 4; i++) made &= (args[i + 1] = PyFloat_FromDouble(v[i])) != NULL;
        r = made ? PyObject_VectorcallMethod(s_send_attitude, args, 5 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL) : NULL;
        for (int i = 1; i < 5; i++) Py_XDECREF(args[i]);
        if (r) {
            Py_DECREF(r);
            sent = 1;
        } else if (made && PyErr_ExceptionMatches(PyExc_Exception)) {
            /* the reference's except branch (Gate._send_failed), the lock held as there */
            PyObject *type, *value, *tb;
            PyErr_Fetch(&type, &value, &tb);
            PyErr_NormalizeException(&type, &value, &tb);
            if (tb) PyException_SetTraceback(value, tb);
            PyObject *fargs[3] = {gate, link, value};
            r = PyObject_VectorcallMethod(s_send_failed, fargs, 3 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
            Py_XDECREF(type);
            Py_XDECREF(value);
            Py_XDECREF(tb);
            if (r) {
                Py_DECREF(r);
                sent = 0;
            }
        }
    }
    if (release(lock) < 0) sent = -1;
out:
    Py_DECREF(link);
    Py_DECREF(lock);
    return sent;
}

/* fly(loop, now, recv) -> bool (see the module docstring) */
static PyObject *fly(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "fly(loop, now, recv)");
        return NULL;
    }
    PyObject *loop = args[0], *now_o = args[1], *recv_o = args[2];
    if (!PyFloat_CheckExact(now_o) || (recv_o != Py_None && !PyFloat_CheckExact(recv_o))) Py_RETURN_FALSE;
    double now = PyFloat_AS_DOUBLE(now_o);
    /* every object the tick uses, read first */
    enum { REQ, GATE, CMD, OK, TR, TARGET, OWN, CFG, SAF, STEP, FENCE, LO, HI, TRS, TGT, PLAN, N_REF };
    PyObject *o[N_REF] = {NULL};
    PyObject *sp = NULL, *call = NULL, *t_sent = NULL, *timing = NULL, *rs_o = NULL, *rec = NULL, *phase = NULL,
             *t_ns = NULL, *res = NULL;
    PyObject *result = NULL;
    double p[3], lo[3], hi[3], rs, mto, tto, max_tilt;
    /* -- read only: anything unusual is the Python's tick, nothing changed -- */
    int usual = (o[REQ] = peek(loop, s_phase_request)) && o[REQ] == Py_None &&    /* no phase change */
                (o[GATE] = peek(loop, s_gate)) && (o[CMD] = peek(o[GATE], s_commanding)) && o[CMD] == Py_True &&
                (o[OK] = peek(o[GATE], s_setpoint_ok)) && o[OK] != Py_None &&      /* its check compiled */
                peek_float(o[GATE], s_max_tilt, &max_tilt) && (o[TR] = peek(loop, s_self_track)) &&
                (o[TARGET] = peek(loop, s_target_track)) && (o[OWN] = peek(o[TR], s_snapshot)) &&
                PyTuple_CheckExact(o[OWN]) && PyTuple_GET_SIZE(o[OWN]) == 3 &&
                floats3(PyTuple_GET_ITEM(o[OWN], 0), p) && peek_float(o[TR], s_received_s, &rs) &&
                (o[CFG] = peek(loop, s_cfg)) && (o[SAF] = peek(o[CFG], s_safety)) &&
                peek_float(o[SAF], s_mocap_timeout, &mto) && peek_float(o[SAF], s_target_timeout, &tto) &&
                (o[STEP] = peek(loop, s_step)) && (o[FENCE] = peek(o[STEP], s_fence)) &&
                (o[LO] = peek(o[FENCE], s_lo)) && (o[HI] = peek(o[FENCE], s_hi)) && floats3(o[LO], lo) &&
                floats3(o[HI], hi) &&
                /* safety.evaluate finds nothing wrong: own mocap fresh, inside the geofence */
                now - rs <= mto && lo[0] <= p[0] && p[0] <= hi[0] && lo[1] <= p[1] && p[1] <= hi[1] &&
                lo[2] <= p[2] && p[2] <= hi[2] && (o[TRS] = peek(o[TARGET], s_received_s)) &&
                (o[TRS] == Py_None || PyFloat_CheckExact(o[TRS])) && (o[TGT] = peek(o[TARGET], s_snapshot)) &&
                (o[TGT] == Py_None || (PyTuple_CheckExact(o[TGT]) && PyTuple_GET_SIZE(o[TGT]) >= 1)) &&
                (o[PLAN] = peek(loop, s_plan));
    if (!usual) {
        result = Py_False;
        goto out;
    }
    int lost = o[TRS] == Py_None || !(now - PyFloat_AS_DOUBLE(o[TRS]) <= tto);
    /* -- the tick, in the Python's order, its errors raised as there -- */
    if (PyObject_SetAttr(loop, s_target_lost, lost ? Py_True : Py_False) < 0) goto out;
    if (!(call = PyObject_GetAttr(o[STEP], s_step))) goto out;
    {
        PyObject *own = o[OWN];
        PyObject *sargs[8] = {NULL,
                              now_o,
                              PyTuple_GET_ITEM(own, 0),
                              PyTuple_GET_ITEM(own, 2),
                              PyTuple_GET_ITEM(own, 1),
                              o[TGT] == Py_None ? Py_None : PyTuple_GET_ITEM(o[TGT], 0),
                              lost ? Py_False : Py_True,
                              o[PLAN]};
        if (!(sp = PyObject_Vectorcall(call, sargs + 1, 7 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL))) goto out;
    }
    int sent = gate_send(o[GATE], sp, max_tilt);
    if (sent < 0) goto out;
    if (sent) {
        /* time.monotonic and time.time_ns looked up per call, as the Python's global lookup does */
        if (!(t_sent = PyObject_CallMethodNoArgs(time_mod, s_monotonic))) goto out;
        if (!(timing = PyObject_GetAttr(loop, s_timing))) goto out;
        if (recv_o != Py_None && record_since(timing, s_latencies, t_sent, recv_o) < 0) goto out;
        if (!(rs_o = PyObject_GetAttr(o[TR], s_received_s))) goto out;
        if (rs_o != Py_None && record_since(timing, s_data_age, t_sent, rs_o) < 0) goto out;
        if (PyObject_SetAttr(loop, s_last_setpoint, sp) < 0) goto out;
        if (!(rec = PyObject_GetAttr(loop, s_recorder))) goto out;
        if (!(t_ns = PyObject_CallMethodNoArgs(time_mod, s_time_ns))) goto out;
        if (!(phase = PyObject_GetAttr(o[STEP], s_phase))) goto out;
        PyObject *rargs[4] = {rec, t_ns, sp, phase};
        if (!(res = PyObject_VectorcallMethod(s_record_setpoint, rargs, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL)))
            goto out;
    }
    result = Py_True;
out:
    for (int i = 0; i < N_REF; i++) Py_XDECREF(o[i]);
    Py_XDECREF(sp);
    Py_XDECREF(call);
    Py_XDECREF(t_sent);
    Py_XDECREF(timing);
    Py_XDECREF(rs_o);
    Py_XDECREF(rec);
    Py_XDECREF(phase);
    Py_XDECREF(t_ns);
    Py_XDECREF(res);
    Py_XINCREF(result);
    return result;
}

static PyMethodDef methods[] = {
    {"setpoint_ok", (PyCFunction)(void (*)(void))setpoint_ok, METH_FASTCALL,
     "setpoint_ok(sp, max_tilt_deg) -> True only where safety.setpoint_problem gives ''."},
    {"fly", (PyCFunction)(void (*)(void))fly, METH_FASTCALL,
     "fly(loop, now, recv) -> bool: ControlLoop._setpoint for the usual tick; False: nothing done."},
    {"tilt_deg", py_tilt_deg, METH_VARARGS, "tilt_deg(roll_deg, pitch_deg, yaw_deg): safety.tilt_deg (finite)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_step_c", "Compiled setpoint check of flightd.", -1,
                                    methods};

PyMODINIT_FUNC PyInit__step_c(void) {
    s_roll = PyUnicode_InternFromString("roll_deg");
    s_pitch = PyUnicode_InternFromString("pitch_deg");
    s_yaw = PyUnicode_InternFromString("yaw_deg");
    s_thrust = PyUnicode_InternFromString("thrust_norm");
    s_other = PyUnicode_InternFromString("_other");
    if (!s_roll || !s_pitch || !s_yaw || !s_thrust || !s_other) return NULL;
    struct {
        PyObject **dst;
        const char *s;
    } names[] = {
        {&s_append, "append"},
        {&s_phase_request, "_phase_request"},
        {&s_gate, "_gate"},
        {&s_commanding, "_commanding"},
        {&s_setpoint_ok, "_setpoint_ok"},
        {&s_self_track, "self_track"},
        {&s_target_track, "target_track"},
        {&s_snapshot, "snapshot"},
        {&s_received_s, "received_s"},
        {&s_step, "step"},
        {&s_fence, "fence"},
        {&s_lo, "_lo"},
        {&s_hi, "_hi"},
        {&s_cfg, "cfg"},
        {&s_safety, "safety"},
        {&s_mocap_timeout, "mocap_timeout_s"},
        {&s_target_timeout, "target_timeout_s"},
        {&s_target_lost, "target_lost"},
        {&s_plan, "_plan"},
        {&s_max_tilt, "_max_tilt_deg"},
        {&s_link, "link"},
        {&s_send_lock, "send_lock"},
        {&s_acquire, "acquire"},
        {&s_release, "release"},
        {&s_send_attitude, "send_attitude"},
        {&s_send, "send"},
        {&s_send_failed, "_send_failed"},
        {&s_timing, "timing"},
        {&s_latencies, "latencies_s"},
        {&s_data_age, "data_age_s"},
        {&s_last_setpoint, "last_setpoint"},
        {&s_recorder, "_recorder"},
        {&s_record_setpoint, "record_setpoint"},
        {&s_phase, "phase"},
    };
    for (size_t i = 0; i < sizeof(names) / sizeof(names[0]); i++)
        if (!(*names[i].dst = PyUnicode_InternFromString(names[i].s))) return NULL;
    s_monotonic = PyUnicode_InternFromString("monotonic");
    s_time_ns = PyUnicode_InternFromString("time_ns");
    if (!s_monotonic || !s_time_ns || !(time_mod = PyImport_ImportModule("time"))) return NULL;
    if (PyType_Ready(&RingType) < 0) return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (!mod) return NULL;
    Py_INCREF(&RingType);
    /* gate.py and timing.py use only a build of their API (a stale build of an older source is skipped) */
    if (PyModule_AddObject(mod, "Ring", (PyObject *)&RingType) < 0 || PyModule_AddIntConstant(mod, "API", 1) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
