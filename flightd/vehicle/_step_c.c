/*
 * Compiled last check of a setpoint: flightd.vehicle.safety.setpoint_problem's verdict for the
 * usual setpoint (optional extension, built by setup.py). Runs on the control thread, one call
 * per sent setpoint (flightd.vehicle.gate.Gate.send).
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

static PyObject *setpoint_ok(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "setpoint_ok(sp, max_tilt_deg)");
        return NULL;
    }
    double roll, pitch, yaw, thrust;
    PyObject *sp = args[0], *bound = args[1];
    if (!PyFloat_CheckExact(bound) || !take_field(sp, s_roll, &roll) || !take_field(sp, s_pitch, &pitch) ||
        !take_field(sp, s_yaw, &yaw) || !take_field(sp, s_thrust, &thrust))
        Py_RETURN_FALSE;
    if (!(isfinite(roll) && isfinite(pitch) && isfinite(yaw) && isfinite(thrust))) Py_RETURN_FALSE;
    if (!(0.0 <= thrust && thrust <= 1.0)) Py_RETURN_FALSE;
    double max_tilt = PyFloat_AS_DOUBLE(bound);
    /* the pure check's `tilt > max_tilt_deg + 1e-6` refuses; NaN bound: never refuses there */
    if (tilt_deg(roll, pitch, yaw) > max_tilt + 1e-6) Py_RETURN_FALSE;
    Py_RETURN_TRUE;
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

static PyMethodDef methods[] = {
    {"setpoint_ok", (PyCFunction)(void (*)(void))setpoint_ok, METH_FASTCALL,
     "setpoint_ok(sp, max_tilt_deg) -> True only where safety.setpoint_problem gives ''."},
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
