/*
 * Compiled message packing of the flight log (optional extension, built by setup.py). Runs on a
 * flight log's writer thread (flightd.io.flightlog._McapFile.write_batch), one call per run of
 * usual records in a batch.
 *
 * encode_setpoint(values), encode_planner(values), encode_frame_transform(values) and
 * encode_pose_in_frame(values) give the JSON bytes that flightd.vehicle.outputs' functions of
 * the same names give, for the usual values only (plain finite floats, plain ints, str, the
 * usual tuple and list shapes), and None for anything else: the caller then runs the Python
 * function, which is the reference. A float is written as float.__repr__ writes it (the same
 * CPython call, PyOS_double_to_string with 'r'), a string as json.encoder's
 * encode_basestring_ascii writes it (printable ASCII without a quote or a backslash is copied,
 * anything else is handed to that function itself), an int as its decimal digits.
 *
 * pack(batch, i, channels, parts, size, lo, hi, limit, encoders) does what write_batch's loop
 * does for batch[i:], item by item, on the same objects (so the pure loop and this one run on
 * one state): a (topic, t_ns, data) item, or a (topic, t_ns, encode, values) item whose encode
 * is a key of `encoders` mapping to one of this module's encoders and whose values it takes,
 * becomes one MCAP Message record (opcode, length, channel id, sequence, log time, publish time,
 * data) appended to `parts` as one bytes object; the channel entry channels[topic] =
 * [channel id, next sequence, flat list of (log time, offset in chunk)] is advanced. It stops at
 * the end of the batch, after the item that takes the chunk past `limit` bytes, or before any
 * item it does not take (the stop marker, a topic without a channel yet, another encoder, values
 * its encoder leaves to Python, a time that is not a plain int in the uint64 range, a sequence
 * past uint32), having changed nothing for that item: the caller runs the pure code on it.
 * Returns (next index, size, lo, hi, messages added); lo and hi are the chunk's time range, the
 * same objects back while the chunk is empty (size 0). ENCODERS is an empty dict for the module
 * that defines the Python encoders to map each of them to its twin here (what flightlog passes
 * as `encoders`). The module's API constant (1) names this interface.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

static PyObject *json_str; /* json.encoder.encode_basestring_ascii */
static PyObject *s_roll_deg, *s_pitch_deg, *s_yaw_deg, *s_thrust_norm, *s_reference_m, *s_velocity_ref_m_s,
    *s_yaw_ref_rad, *s_force_n, *s_hover_thrust_norm, *s_hover_test_ratio, *s_note;

#define HEAD 31 /* a Message record's opcode (1), length (8), channel (2), sequence (4), times (16) */

/* ---- an output buffer: HEAD bytes reserved for the record's head, then the JSON ----------- */

typedef struct {
    char *p;
    Py_ssize_t n, cap;
    char local[1024];
} Buf;

static void buf_init(Buf *b) {
    b->p = b->local;
    b->n = HEAD;
    b->cap = sizeof b->local;
}

static void buf_free(Buf *b) {
    if (b->p != b->local)
        PyMem_Free(b->p);
}

static int buf_grow(Buf *b, Py_ssize_t more) {
    if (b->n + more <= b->cap)
        return 0;
    Py_ssize_t cap = b->cap;
    while (cap < b->n + more)
        cap *= 2;
    char *p = PyMem_Malloc(cap);
    if (p == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    memcpy(p, b->p, b->n);
    buf_free(b);
    b->p = p;
    b->cap = cap;
    return 0;
}

static int put(Buf *b, const char *s, Py_ssize_t len) {
    if (buf_grow(b, len) < 0)
        return -1;
    memcpy(b->p + b->n, s, len);
    b->n += len;
    return 0;
}

#define LIT(b, s) put((b), (s), (Py_ssize_t)(sizeof(s) - 1))

/* float.__repr__ of a finite double */
static int put_float(Buf *b, double x) {
    char *s = PyOS_double_to_string(x, 'r', 0, Py_DTSF_ADD_DOT_0, NULL);
    if (s == NULL)
        return -1;
    int r = put(b, s, (Py_ssize_t)strlen(s));
    PyMem_Free(s);
    return r;
}

static int put_ll(Buf *b, long long v) {
    char s[32];
    int len = snprintf(s, sizeof s, "%lld", v);
    return put(b, s, len);
}

static int put_ull(Buf *b, unsigned long long v) {
    char s[32];
    int len = snprintf(s, sizeof s, "%llu", v);
    return put(b, s, len);
}

/* json's encode_basestring_ascii of an exact str */
static int put_str(Buf *b, PyObject *s) {
    if (PyUnicode_IS_ASCII(s)) {
        const char *c = (const char *)PyUnicode_1BYTE_DATA(s);
        Py_ssize_t len = PyUnicode_GET_LENGTH(s), k;
        for (k = 0; k < len; k++) {
            unsigned char ch = (unsigned char)c[k];
            if (ch < 0x20 || ch > 0x7e || ch == '"' || ch == '\\')
                break;
        }
        if (k == len) {
            if (buf_grow(b, len + 2) < 0)
                return -1;
            b->p[b->n++] = '"';
            memcpy(b->p + b->n, c, len);
            b->n += len;
            b->p[b->n++] = '"';
            return 0;
        }
    }
    PyObject *e = PyObject_CallOneArg(json_str, s);
    if (e == NULL)
        return -1;
    Py_ssize_t len;
    const char *c = PyUnicode_Check(e) ? PyUnicode_AsUTF8AndSize(e, &len) : NULL;
    int r = c == NULL ? -1 : put(b, c, len);
    if (c == NULL && !PyErr_Occurred())
        PyErr_SetString(PyExc_TypeError, "encode_basestring_ascii returned no str");
    Py_DECREF(e);
    return r;
}

/* ---- reading the values: 1 taken, 0 not the usual kind (left to Python), -1 error ---------- */

static int plain_float(PyObject *o, double *out) {
    if (!PyFloat_CheckExact(o))
        return 0;
    double x = PyFloat_AS_DOUBLE(o);
    if (!isfinite(x))
        return 0;
    *out = x;
    return 1;
}

/* the n items of an exact tuple or list of exactly n items (borrowed), else 0 */
static PyObject **items_of(PyObject *o, Py_ssize_t n) {
    if (PyTuple_CheckExact(o))
        return PyTuple_GET_SIZE(o) == n ? &PyTuple_GET_ITEM(o, 0) : NULL;
    if (PyList_CheckExact(o))
        return PyList_GET_SIZE(o) == n ? &PyList_GET_ITEM(o, 0) : NULL;
    return NULL;
}

static int plain_floats(PyObject *o, Py_ssize_t n, double *out) {
    PyObject **it = items_of(o, n);
    if (it == NULL)
        return 0;
    for (Py_ssize_t k = 0; k < n; k++)
        if (!plain_float(it[k], &out[k]))
            return 0;
    return 1;
}

static int plain_ll(PyObject *o, long long *out) {
    if (!PyLong_CheckExact(o))
        return 0;
    int overflow;
    long long v = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow || (v == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    *out = v;
    return 1;
}

/* an exact int in [0, 2**64) */
static int plain_u64(PyObject *o, unsigned long long *out) {
    if (!PyLong_CheckExact(o))
        return 0;
    unsigned long long v = PyLong_AsUnsignedLongLong(o); /* OverflowError when negative */
    if (v == (unsigned long long)-1 && PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    *out = v;
    return 1;
}

static int is_list_of_plain_ints(PyObject *o) {
    if (!PyList_CheckExact(o))
        return 0;
    long long v;
    for (Py_ssize_t k = 0; k < PyList_GET_SIZE(o); k++)
        if (!plain_ll(PyList_GET_ITEM(o, k), &v))
            return 0;
    return 1;
}

static int put_int_list(Buf *b, PyObject *o) {
    long long v = 0;
    for (Py_ssize_t k = 0; k < PyList_GET_SIZE(o); k++) {
        plain_ll(PyList_GET_ITEM(o, k), &v);
        if ((k && LIT(b, ",") < 0) || put_ll(b, v) < 0)
            return -1;
    }
    return 0;
}

/* getattr(o, name) if it is an exact finite float (1), 0 for anything else (no error set) */
static int attr_float(PyObject *o, PyObject *name, double *out) {
    PyObject *v = PyObject_GetAttr(o, name);
    if (v == NULL) {
        PyErr_Clear();
        return 0;
    }
    int r = plain_float(v, out);
    Py_DECREF(v);
    return r;
}

static int attr_floats(PyObject *o, PyObject *name, Py_ssize_t n, double *out) {
    PyObject *v = PyObject_GetAttr(o, name);
    if (v == NULL) {
        PyErr_Clear();
        return 0;
    }
    int r = plain_floats(v, n, out);
    Py_DECREF(v);
    return r;
}

/* ---- the records ---------------------------------------------------------------------------- */

typedef int (*Encoder)(Buf *, PyObject *);

/* outputs.encode_setpoint: values = (sp, phase) */
static int enc_setpoint(Buf *b, PyObject *values) {
    PyObject **v = items_of(values, 2);
    if (v == NULL || !PyTuple_CheckExact(values) || !PyUnicode_CheckExact(v[1]))
        return 0;
    PyObject *sp = v[0], *phase = v[1];
    double f[16];
    if (!attr_float(sp, s_roll_deg, &f[0]) || !attr_float(sp, s_pitch_deg, &f[1]) ||
        !attr_float(sp, s_yaw_deg, &f[2]) || !attr_float(sp, s_thrust_norm, &f[3]) ||
        !attr_floats(sp, s_reference_m, 3, &f[4]) || !attr_floats(sp, s_velocity_ref_m_s, 3, &f[7]) ||
        !attr_float(sp, s_yaw_ref_rad, &f[10]) || !attr_floats(sp, s_force_n, 3, &f[11]) ||
        !attr_float(sp, s_hover_thrust_norm, &f[14]) || !attr_float(sp, s_hover_test_ratio, &f[15]))
        return 0;
    PyObject *note = PyObject_GetAttr(sp, s_note);
    if (note == NULL) {
        PyErr_Clear();
        return 0;
    }
    int r = 0;
    if (PyUnicode_CheckExact(note)) {
        r = -1;
        if (LIT(b, "{\"roll_deg\":") < 0 || put_float(b, f[0]) < 0 || LIT(b, ",\"pitch_deg\":") < 0 ||
            put_float(b, f[1]) < 0 || LIT(b, ",\"yaw_deg\":") < 0 || put_float(b, f[2]) < 0 ||
            LIT(b, ",\"thrust_norm\":") < 0 || put_float(b, f[3]) < 0 || LIT(b, ",\"reference_m\":[") < 0 ||
            put_float(b, f[4]) < 0 || LIT(b, ",") < 0 || put_float(b, f[5]) < 0 || LIT(b, ",") < 0 ||
            put_float(b, f[6]) < 0 || LIT(b, "],\"velocity_ref_m_s\":[") < 0 || put_float(b, f[7]) < 0 ||
            LIT(b, ",") < 0 || put_float(b, f[8]) < 0 || LIT(b, ",") < 0 || put_float(b, f[9]) < 0 ||
            LIT(b, "],\"yaw_ref_rad\":") < 0 || put_float(b, f[10]) < 0 || LIT(b, ",\"force_n\":[") < 0 ||
            put_float(b, f[11]) < 0 || LIT(b, ",") < 0 || put_float(b, f[12]) < 0 || LIT(b, ",") < 0 ||
            put_float(b, f[13]) < 0 || LIT(b, "],\"hover_thrust_norm\":") < 0 || put_float(b, f[14]) < 0 ||
            LIT(b, ",\"hover_test_ratio\":") < 0 || put_float(b, f[15]) < 0 || LIT(b, ",\"phase\":") < 0 ||
            put_str(b, phase) < 0 || LIT(b, ",\"note\":") < 0 || put_str(b, note) < 0 || LIT(b, "}") < 0)
            goto done;
        r = 1;
    }
done:
    Py_DECREF(note);
    return r;
}

static int put_vec3(Buf *b, const double *f) {
    return (LIT(b, "[") < 0 || put_float(b, f[0]) < 0 || LIT(b, ",") < 0 || put_float(b, f[1]) < 0 ||
            LIT(b, ",") < 0 || put_float(b, f[2]) < 0 || LIT(b, "]") < 0)
               ? -1
               : 0;
}

/* outputs.encode_planner: values in the order of outputs.PLANNER_FIELDS */
static int enc_planner(Buf *b, PyObject *values) {
    PyObject **v = items_of(values, 11);
    if (v == NULL || !PyTuple_CheckExact(values))
        return 0;
    /* p_d, v_d, yaw, cost, n, peers, avoided, plan_s, own, own_from, own_v */
    double p_d[3], v_d[3], yaw, cost, plan_s, own[3], own_v[3];
    long long n;
    int has_v = v[10] != Py_None;
    if (!PyList_CheckExact(v[0]) || !plain_floats(v[0], 3, p_d) || !PyList_CheckExact(v[1]) ||
        !plain_floats(v[1], 3, v_d) || !plain_float(v[2], &yaw) || !plain_float(v[3], &cost) ||
        !plain_ll(v[4], &n) || !is_list_of_plain_ints(v[5]) || !is_list_of_plain_ints(v[6]) ||
        !plain_float(v[7], &plan_s) || !PyList_CheckExact(v[8]) || !plain_floats(v[8], 3, own) ||
        !PyUnicode_CheckExact(v[9]) || (has_v && (!PyList_CheckExact(v[10]) || !plain_floats(v[10], 3, own_v))))
        return 0;
    if (LIT(b, "{\"p_d_m\":") < 0 || put_vec3(b, p_d) < 0 || LIT(b, ",\"v_d_m_s\":") < 0 || put_vec3(b, v_d) < 0 ||
        LIT(b, ",\"yaw_rad\":") < 0 || put_float(b, yaw) < 0 || LIT(b, ",\"cost\":") < 0 || put_float(b, cost) < 0 ||
        LIT(b, ",\"n\":") < 0 || put_ll(b, n) < 0 || LIT(b, ",\"peers\":[") < 0 || put_int_list(b, v[5]) < 0 ||
        LIT(b, "],\"avoided\":[") < 0 || put_int_list(b, v[6]) < 0 || LIT(b, "],\"plan_s\":") < 0 ||
        put_float(b, plan_s) < 0 || LIT(b, ",\"own_m\":") < 0 || put_vec3(b, own) < 0 ||
        LIT(b, ",\"own_from\":") < 0 || put_str(b, v[9]) < 0 || LIT(b, ",\"own_v_m_s\":") < 0 ||
        (has_v ? put_vec3(b, own_v) : LIT(b, "null")) < 0 || LIT(b, "}") < 0)
        return -1;
    return 1;
}

/* the time, position and [x, y, z, w] of a pose record; 0 when not the usual kind */
static int pose_parts(PyObject *t, PyObject *position, PyObject *q, unsigned long long *t_ns, double *f) {
    double wxyz[4];
    if (!plain_u64(t, t_ns) || !plain_floats(position, 3, f) || !plain_floats(q, 4, wxyz))
        return 0;
    f[3] = wxyz[1];
    f[4] = wxyz[2];
    f[5] = wxyz[3];
    f[6] = wxyz[0];
    return 1;
}

static int put_timestamp(Buf *b, unsigned long long t_ns) {
    return (LIT(b, "{\"timestamp\":{\"sec\":") < 0 || put_ull(b, t_ns / 1000000000ULL) < 0 ||
            LIT(b, ",\"nsec\":") < 0 || put_ull(b, t_ns % 1000000000ULL) < 0 || LIT(b, "},") < 0)
               ? -1
               : 0;
}

static int put_xyz(Buf *b, const double *f) {
    return (LIT(b, "{\"x\":") < 0 || put_float(b, f[0]) < 0 || LIT(b, ",\"y\":") < 0 || put_float(b, f[1]) < 0 ||
            LIT(b, ",\"z\":") < 0 || put_float(b, f[2]) < 0)
               ? -1
               : 0;
}

static int put_xyzw(Buf *b, const double *f) {
    return (put_xyz(b, f) < 0 || LIT(b, ",\"w\":") < 0 || put_float(b, f[3]) < 0 || LIT(b, "}") < 0) ? -1 : 0;
}

/* outputs.encode_frame_transform: values = (t_ns, parent, child, position_m, q_wxyz) */
static int enc_frame_transform(Buf *b, PyObject *values) {
    PyObject **v = items_of(values, 5);
    unsigned long long t_ns;
    double f[7];
    if (v == NULL || !PyTuple_CheckExact(values) || !PyUnicode_CheckExact(v[1]) || !PyUnicode_CheckExact(v[2]) ||
        !pose_parts(v[0], v[3], v[4], &t_ns, f))
        return 0;
    if (put_timestamp(b, t_ns) < 0 || LIT(b, "\"parent_frame_id\":") < 0 || put_str(b, v[1]) < 0 ||
        LIT(b, ",\"child_frame_id\":") < 0 || put_str(b, v[2]) < 0 || LIT(b, ",\"translation\":") < 0 ||
        put_xyz(b, f) < 0 || LIT(b, "},\"rotation\":") < 0 || put_xyzw(b, f + 3) < 0 || LIT(b, "}") < 0)
        return -1;
    return 1;
}

/* outputs.encode_pose_in_frame: values = (t_ns, frame_id, position_m, q_wxyz) */
static int enc_pose_in_frame(Buf *b, PyObject *values) {
    PyObject **v = items_of(values, 4);
    unsigned long long t_ns;
    double f[7];
    if (v == NULL || !PyTuple_CheckExact(values) || !PyUnicode_CheckExact(v[1]) ||
        !pose_parts(v[0], v[2], v[3], &t_ns, f))
        return 0;
    if (put_timestamp(b, t_ns) < 0 || LIT(b, "\"frame_id\":") < 0 || put_str(b, v[1]) < 0 ||
        LIT(b, ",\"pose\":{\"position\":") < 0 || put_xyz(b, f) < 0 || LIT(b, "},\"orientation\":") < 0 ||
        put_xyzw(b, f + 3) < 0 || LIT(b, "}}") < 0)
        return -1;
    return 1;
}

/* the JSON alone, for the module's encode_* functions: bytes, or None when left to Python */
static PyObject *encode_alone(Encoder enc, PyObject *values) {
    Buf b;
    buf_init(&b);
    int r = enc(&b, values);
    PyObject *out = r < 0 ? NULL : r == 0 ? Py_NewRef(Py_None) : PyBytes_FromStringAndSize(b.p + HEAD, b.n - HEAD);
    buf_free(&b);
    return out;
}

static PyObject *py_encode_setpoint(PyObject *m, PyObject *values) { return encode_alone(enc_setpoint, values); }
static PyObject *py_encode_planner(PyObject *m, PyObject *values) { return encode_alone(enc_planner, values); }
static PyObject *py_encode_frame_transform(PyObject *m, PyObject *values) {
    return encode_alone(enc_frame_transform, values);
}
static PyObject *py_encode_pose_in_frame(PyObject *m, PyObject *values) {
    return encode_alone(enc_pose_in_frame, values);
}

/* this module's encoder behind one of its encode_* functions, or NULL */
static Encoder encoder_of(PyObject *fn) {
    if (fn == NULL || !PyCFunction_Check(fn))
        return NULL;
    PyCFunction c = PyCFunction_GET_FUNCTION(fn);
    if (c == (PyCFunction)py_encode_setpoint)
        return enc_setpoint;
    if (c == (PyCFunction)py_encode_planner)
        return enc_planner;
    if (c == (PyCFunction)py_encode_frame_transform)
        return enc_frame_transform;
    if (c == (PyCFunction)py_encode_pose_in_frame)
        return enc_pose_in_frame;
    return NULL;
}

/* ---- packing ---------------------------------------------------------------------------- */

static void st_u16(char *p, unsigned v) {
    p[0] = (char)(v & 0xff);
    p[1] = (char)(v >> 8);
}
static void st_u32(char *p, uint32_t v) {
    for (int k = 0; k < 4; k++)
        p[k] = (char)(v >> (8 * k));
}
static void st_u64(char *p, uint64_t v) {
    for (int k = 0; k < 8; k++)
        p[k] = (char)(v >> (8 * k));
}

static void put_head(char *p, Py_ssize_t data_len, unsigned cid, uint32_t seq, uint64_t t) {
    p[0] = 0x05; /* Opcode.MESSAGE */
    st_u64(p + 1, (uint64_t)(22 + data_len));
    st_u16(p + 9, cid);
    st_u32(p + 11, seq);
    st_u64(p + 15, t);
    st_u64(p + 23, t);
}

/* one (topic, t_ns, data) or (topic, t_ns, encode, values) item, its channel entry `ch`
 * checked: 1 appended to `parts` and `ch` advanced, 0 left to Python (nothing changed), -1 error */
static int pack_one(Buf *b, PyObject *item, PyObject *ch, PyObject *parts, PyObject *encoders, uint64_t t,
                    long long *size) {
    long long cid, seq;
    if (!plain_ll(PyList_GET_ITEM(ch, 0), &cid) || !plain_ll(PyList_GET_ITEM(ch, 1), &seq) || cid < 0 ||
        cid > 0xffff || seq < 0 || seq > 0xffffffffLL)
        return 0;
    PyObject *msg;
    if (PyTuple_GET_SIZE(item) == 3) {
        PyObject *data = PyTuple_GET_ITEM(item, 2);
        if (!PyBytes_CheckExact(data))
            return 0;
        Py_ssize_t n = PyBytes_GET_SIZE(data);
        msg = PyBytes_FromStringAndSize(NULL, HEAD + n);
        if (msg == NULL)
            return -1;
        memcpy(PyBytes_AS_STRING(msg) + HEAD, PyBytes_AS_STRING(data), n);
    } else {
        PyObject *fn = PyDict_GetItemWithError(encoders, PyTuple_GET_ITEM(item, 2));
        if (fn == NULL && PyErr_Occurred()) { /* an unhashable encoder: the pure code's */
            if (!PyErr_ExceptionMatches(PyExc_TypeError))
                return -1;
            PyErr_Clear();
            return 0;
        }
        Encoder enc = encoder_of(fn);
        if (enc == NULL)
            return 0;
        b->n = HEAD;
        int r = enc(b, PyTuple_GET_ITEM(item, 3));
        if (r <= 0)
            return r;
        msg = PyBytes_FromStringAndSize(b->p, b->n);
        if (msg == NULL)
            return -1;
    }
    Py_ssize_t data_len = PyBytes_GET_SIZE(msg) - HEAD;
    put_head(PyBytes_AS_STRING(msg), data_len, (unsigned)cid, (uint32_t)seq, t);
    PyObject *next = PyLong_FromLongLong(seq + 1), *off = PyLong_FromLongLong(*size);
    int r = -1;
    if (next != NULL && off != NULL && PyList_Append(parts, msg) == 0) {
        PyObject *entries = PyList_GET_ITEM(ch, 2);
        if (PyList_Append(entries, PyTuple_GET_ITEM(item, 1)) == 0 && PyList_Append(entries, off) == 0) {
            PyList_SetItem(ch, 1, next); /* steals next */
            next = NULL;
            *size += HEAD + data_len;
            r = 1;
        }
    }
    Py_XDECREF(next);
    Py_XDECREF(off);
    Py_DECREF(msg);
    return r;
}

static PyObject *py_pack(PyObject *m, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "pack takes 9 arguments");
        return NULL;
    }
    PyObject *batch = args[0], *channels = args[2], *parts = args[3], *lo_o = args[5], *hi_o = args[6],
             *encoders = args[8];
    if (!PyList_CheckExact(batch) || !PyDict_CheckExact(channels) || !PyList_CheckExact(parts) ||
        !PyDict_CheckExact(encoders)) {
        PyErr_SetString(PyExc_TypeError, "pack: batch, parts must be lists, channels, encoders dicts");
        return NULL;
    }
    Py_ssize_t i = PyLong_AsSsize_t(args[1]);
    long long size = PyLong_AsLongLong(args[4]), limit = PyLong_AsLongLong(args[7]);
    if (PyErr_Occurred())
        return NULL;
    uint64_t lo = UINT64_MAX, hi = 0;
    int have = size > 0;
    if (have) {
        lo = PyLong_AsUnsignedLongLong(lo_o);
        hi = PyLong_AsUnsignedLongLong(hi_o);
        if (PyErr_Occurred())
            return NULL;
    }
    Py_ssize_t added = 0;
    Buf b;
    buf_init(&b);
    for (; i < PyList_GET_SIZE(batch); i++) {
        PyObject *item = PyList_GET_ITEM(batch, i); /* the tuple holds what the encoders read */
        if (!PyTuple_CheckExact(item))
            break;
        Py_ssize_t len = PyTuple_GET_SIZE(item);
        if (len != 3 && len != 4)
            break;
        PyObject *topic = PyTuple_GET_ITEM(item, 0), *t_o = PyTuple_GET_ITEM(item, 1);
        uint64_t t;
        if (!PyUnicode_CheckExact(topic) || !plain_u64(t_o, (unsigned long long *)&t))
            break;
        PyObject *ch = PyDict_GetItemWithError(channels, topic);
        if (ch == NULL) {
            if (PyErr_Occurred())
                goto error;
            break;
        }
        if (!PyList_CheckExact(ch) || PyList_GET_SIZE(ch) != 3 || !PyList_CheckExact(PyList_GET_ITEM(ch, 2)))
            break;
        /* the entry stays ours while an encoder reads attributes (Python code, in principle) */
        Py_INCREF(item);
        Py_INCREF(ch);
        int taken = pack_one(&b, item, ch, parts, encoders, t, &size);
        Py_DECREF(ch);
        Py_DECREF(item);
        if (taken < 0)
            goto error;
        if (!taken)
            break;
        if (t < lo)
            lo = t;
        if (t > hi)
            hi = t;
        have = 1;
        added++;
        if (size > limit) {
            i++;
            break;
        }
    }
    buf_free(&b);
    if (!have)
        return Py_BuildValue("(nLOOn)", i, size, lo_o, hi_o, added);
    return Py_BuildValue("(nLKKn)", i, size, (unsigned long long)lo, (unsigned long long)hi, added);
error:
    buf_free(&b);
    return NULL;
}

static PyMethodDef methods[] = {
    {"encode_setpoint", py_encode_setpoint, METH_O, "outputs.encode_setpoint's usual values, or None"},
    {"encode_planner", py_encode_planner, METH_O, "outputs.encode_planner's usual values, or None"},
    {"encode_frame_transform", py_encode_frame_transform, METH_O,
     "outputs.encode_frame_transform's usual values, or None"},
    {"encode_pose_in_frame", py_encode_pose_in_frame, METH_O, "outputs.encode_pose_in_frame's usual values, or None"},
    {"pack", (PyCFunction)(void (*)(void))py_pack, METH_FASTCALL,
     "pack(batch, i, channels, parts, size, lo, hi, limit, encoders) -> (i, size, lo, hi, added)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_flightlog_c", NULL, -1, methods};

PyMODINIT_FUNC PyInit__flightlog_c(void) {
    PyObject *enc = PyImport_ImportModule("json.encoder");
    if (enc == NULL)
        return NULL;
    json_str = PyObject_GetAttrString(enc, "encode_basestring_ascii");
    Py_DECREF(enc);
    if (json_str == NULL)
        return NULL;
#define INTERN(v, s)                                                                                                   \
    if ((v = PyUnicode_InternFromString(s)) == NULL)                                                                   \
        return NULL;
    INTERN(s_roll_deg, "roll_deg");
    INTERN(s_pitch_deg, "pitch_deg");
    INTERN(s_yaw_deg, "yaw_deg");
    INTERN(s_thrust_norm, "thrust_norm");
    INTERN(s_reference_m, "reference_m");
    INTERN(s_velocity_ref_m_s, "velocity_ref_m_s");
    INTERN(s_yaw_ref_rad, "yaw_ref_rad");
    INTERN(s_force_n, "force_n");
    INTERN(s_hover_thrust_norm, "hover_thrust_norm");
    INTERN(s_hover_test_ratio, "hover_test_ratio");
    INTERN(s_note, "note");
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    PyObject *encoders = PyDict_New();
    if (encoders == NULL || PyModule_AddObject(m, "ENCODERS", encoders) < 0) {
        Py_XDECREF(encoders);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "API", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
