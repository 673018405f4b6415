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
 * The module's API constant (1) names this interface.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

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
    if (!s_roll || !s_pitch || !s_yaw || !s_thrust) return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (!mod) return NULL;
    /* gate.py uses only a build of its own API (a stale build of an older source is skipped) */
    if (PyModule_AddIntConstant(mod, "API", 1) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
