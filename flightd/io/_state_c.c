/*
 * Compiled fast path of flightd.io.wire.encode_state_values (optional extension, built by
 * setup.py). Runs on the event loop (the state publisher's slot).
 *
 * encode(vehicle_id, stamp_s, mission_state, position_m, velocity_m_s, q, reference_m,
 * yaw_ref_rad, flight_mode, armed, in_air, healthy, last_error, drops, formation_slot,
 * target_lost, peers_active, peers_avoided, step_m) takes VehicleState's values in its field
 * order and returns the bytes wire._usual_state_json writes (then UTF-8, as wire._checked_size
 * does) for the usual state, written straight into one buffer with no intermediate objects;
 * None for anything else, which the caller then encodes with the pure Python (its fast path or
 * the JSON encoder, with their errors). It writes only:
 * - ints of exact type int within a C long long (written as int.__repr__ does), bools as
 *   true / false, exact floats that are finite (written as float.__repr__ writes them:
 *   PyOS_double_to_string 'r' with Py_DTSF_ADD_DOT_0, the JSON encoder's form);
 * - vectors of exact type list or tuple of the right length (3, 3, 4; the reference 3 and the
 *   step 2 or None), every element an exact finite float, and the sums wire._usual_state_json
 *   takes of them finite (the stamp, position, velocity and q summed in that order; the
 *   reference; the step): it writes exactly the states that function writes, less the ones
 *   this list leaves out;
 * - texts of exact type str with no quote, backslash or control character (such a text is
 *   written as its UTF-8, which is what the encoder's text then encodes to; one that is not
 *   encodable returns None, and the Python raises);
 * - drops an exact dict of str (as texts above) to exact int; peer ids an exact list or tuple
 *   of exact ints in non-decreasing order;
 * - at most MAX_PAYLOAD_BYTES bytes in all (a longer message returns None: the Python raises).
 * Nothing it reads is changed; no Python code runs while it writes. SCHEMA_VERSION and
 * MAX_PAYLOAD_BYTES are the module's constants; wire.py uses the module only when they equal
 * its own.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

#define SCHEMA_VERSION 1
#define MAX_PAYLOAD_BYTES (64 * 1024)

typedef struct {
    char *p;
    Py_ssize_t n;
    Py_ssize_t cap;
    char local[2048];
} Buf;

/* 0 when the message would pass MAX_PAYLOAD_BYTES (or memory runs out: the Python decides) */
static int put(Buf *b, const char *s, Py_ssize_t n) {
    if (b->n + n > MAX_PAYLOAD_BYTES)
        return 0;
    if (b->n + n > b->cap) {
        Py_ssize_t cap = b->cap * 2;
        while (cap < b->n + n)
            cap *= 2;
        char *p = PyMem_Malloc((size_t)cap);
        if (p == NULL)
            return 0;
        memcpy(p, b->p, (size_t)b->n);
        if (b->p != b->local)
            PyMem_Free(b->p);
        b->p = p;
        b->cap = cap;
    }
    memcpy(b->p + b->n, s, (size_t)n);
    b->n += n;
    return 1;
}

static int lit(Buf *b, const char *s) { return put(b, s, (Py_ssize_t)strlen(s)); }

/* an exact finite float as float.__repr__ writes it; added to *acc when acc is not NULL */
static int flt(Buf *b, PyObject *o, double *acc) {
    if (!PyFloat_CheckExact(o))
        return 0;
    double v = PyFloat_AS_DOUBLE(o);
    if (!isfinite(v))
        return 0;
    if (acc != NULL)
        *acc += v;
    char *s = PyOS_double_to_string(v, 'r', 0, Py_DTSF_ADD_DOT_0, NULL);
    if (s == NULL) {
        PyErr_Clear();
        return 0;
    }
    int ok = lit(b, s);
    PyMem_Free(s);
    return ok;
}

/* an exact int within a long long as int.__repr__ writes it; *out its value */
static int integer(Buf *b, PyObject *o, long long *out) {
    if (!PyLong_CheckExact(o))
        return 0;
    int overflow = 0;
    long long v = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow || (v == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    char s[32];
    int n = snprintf(s, sizeof s, "%lld", v);
    if (out != NULL)
        *out = v;
    return put(b, s, n);
}

static int boolean(Buf *b, PyObject *o) {
    if (o == Py_True)
        return lit(b, "true");
    if (o == Py_False)
        return lit(b, "false");
    return 0;
}

/* an exact str with nothing to escape, quoted, as its UTF-8 */
static int text(Buf *b, PyObject *o) {
    if (!PyUnicode_CheckExact(o))
        return 0;
    Py_ssize_t n;
    const char *s = PyUnicode_AsUTF8AndSize(o, &n);
    if (s == NULL) {
        PyErr_Clear();
        return 0;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        unsigned char c = (unsigned char)s[k];
        if (c < 0x20 || c == '"' || c == '\\')
            return 0;
    }
    return put(b, "\"", 1) && put(b, s, n) && put(b, "\"", 1);
}

/* [a,b,...] of an exact list or tuple of n exact finite floats, each added to *acc in order */
static int vec(Buf *b, PyObject *o, Py_ssize_t n, double *acc) {
    if (!PyList_CheckExact(o) && !PyTuple_CheckExact(o))
        return 0;
    if (PySequence_Fast_GET_SIZE(o) != n)
        return 0;
    PyObject **items = PySequence_Fast_ITEMS(o);
    if (!put(b, "[", 1))
        return 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        if (k > 0 && !put(b, ",", 1))
            return 0;
        if (!flt(b, items[k], acc))
            return 0;
    }
    return put(b, "]", 1);
}

/* vec, or null for None; a vector whose sum overflows is not written (wire._float_list) */
static int opt_vec(Buf *b, PyObject *o, Py_ssize_t n) {
    if (o == Py_None)
        return lit(b, "null");
    double acc = 0.0;
    return vec(b, o, n, &acc) && isfinite(acc);
}

/* [i,j,...] of an exact list or tuple of exact ints in non-decreasing order */
static int ids(Buf *b, PyObject *o) {
    if (!PyList_CheckExact(o) && !PyTuple_CheckExact(o))
        return 0;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(o);
    PyObject **items = PySequence_Fast_ITEMS(o);
    long long last = 0;
    if (!put(b, "[", 1))
        return 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        long long v;
        if (k > 0 && !put(b, ",", 1))
            return 0;
        if (!integer(b, items[k], &v))
            return 0;
        if (k > 0 && v < last)
            return 0; /* the message sorts them: the Python does that */
        last = v;
    }
    return put(b, "]", 1);
}

/* {"k":v,...} of an exact dict of texts to exact ints, in the dict's order */
static int counters(Buf *b, PyObject *o) {
    if (!PyDict_CheckExact(o))
        return 0;
    Py_ssize_t pos = 0;
    PyObject *k, *v;
    int first = 1;
    if (!put(b, "{", 1))
        return 0;
    while (PyDict_Next(o, &pos, &k, &v)) {
        if (!first && !put(b, ",", 1))
            return 0;
        first = 0;
        if (!text(b, k) || !put(b, ":", 1) || !integer(b, v, NULL))
            return 0;
    }
    return put(b, "}", 1);
}

/* The usual state's JSON into b; 0 for anything else. Where wire._usual_state_json sums its
 * floats (in the same order) and takes a sum that overflows for an unusual state, so does this:
 * it writes only what that function writes. */
static int write_state(Buf *b, PyObject *const *a) {
    double acc = 0.0; /* stamp, position, velocity, q: wire's math.isfinite(sum(floats)) */
    char head[16];
    snprintf(head, sizeof head, "{\"v\":%d,", SCHEMA_VERSION);
    return lit(b, head) && lit(b, "\"vehicle_id\":") && integer(b, a[0], NULL) &&
           lit(b, ",\"stamp_s\":") && flt(b, a[1], &acc) && lit(b, ",\"mission_state\":") &&
           text(b, a[2]) && lit(b, ",\"position_m\":") && vec(b, a[3], 3, &acc) &&
           lit(b, ",\"velocity_m_s\":") && vec(b, a[4], 3, &acc) && lit(b, ",\"q\":") &&
           vec(b, a[5], 4, &acc) && isfinite(acc) && lit(b, ",\"reference_m\":") && opt_vec(b, a[6], 3) &&
           lit(b, ",\"yaw_ref_rad\":") && (a[7] == Py_None ? lit(b, "null") : flt(b, a[7], NULL)) &&
           lit(b, ",\"flight_mode\":") && text(b, a[8]) && lit(b, ",\"armed\":") &&
           boolean(b, a[9]) && lit(b, ",\"in_air\":") && boolean(b, a[10]) &&
           lit(b, ",\"healthy\":") && boolean(b, a[11]) && lit(b, ",\"last_error\":") &&
           text(b, a[12]) && lit(b, ",\"drops\":") && counters(b, a[13]) &&
           lit(b, ",\"formation_slot\":") &&
           (a[14] == Py_None ? lit(b, "null") : integer(b, a[14], NULL)) &&
           lit(b, ",\"target_lost\":") && boolean(b, a[15]) && lit(b, ",\"peers_active\":") &&
           ids(b, a[16]) && lit(b, ",\"peers_avoided\":") && ids(b, a[17]) &&
           lit(b, ",\"step_m\":") && opt_vec(b, a[18], 2) && lit(b, "}");
}

static PyObject *encode(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 19) {
        PyErr_Format(PyExc_TypeError, "encode() takes 19 arguments (%zd given)", nargs);
        return NULL;
    }
    Buf b;
    b.p = b.local;
    b.n = 0;
    b.cap = (Py_ssize_t)sizeof b.local;
    int ok = write_state(&b, args);
    PyObject *out = ok ? PyBytes_FromStringAndSize(b.p, b.n) : NULL;
    if (b.p != b.local)
        PyMem_Free(b.p);
    if (ok)
        return out; /* NULL only when the bytes could not be made: that error stands */
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"encode", (PyCFunction)(void (*)(void))encode, METH_FASTCALL,
     "encode(*values): the usual state's bytes, or None (see the module's source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_state_c", "Compiled fast path of wire.encode_state_values.", -1,
    methods,
};

PyMODINIT_FUNC PyInit__state_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddIntConstant(m, "SCHEMA_VERSION", SCHEMA_VERSION) < 0 ||
        PyModule_AddIntConstant(m, "MAX_PAYLOAD_BYTES", MAX_PAYLOAD_BYTES) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
