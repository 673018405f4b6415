/*
 * Compiled fast path of flightd.io.wire.decode_peer_state (optional extension, built by
 * setup.py). Runs on whichever thread drains the peer states (the event loop or the planner).
 *
 * match(payload) takes a bytes-like payload and returns, for a payload in exactly the layout
 * flightd's own encoder writes (wire._usual_state_json: every field in its order, no
 * whitespace), the tuple of wire.PeerStateFields' values; None for anything else, which the
 * caller then decodes in full. It accepts what wire._PEER_STATE_RX (the same grammar as a
 * regular expression, used where this module is not built) accepts, but for states with more
 * than MAX_DROPS counters, and computes the same values:
 * - ASCII only; strings without escapes, quotes or control characters (names at most
 *   MAX_NAME_CHARS), the drops' keys without duplicates;
 * - a float is a JSON number with a fraction or an exponent, at most 20 integer digits and a
 *   positive exponent of at most two digits after leading zeros (always finite), converted by
 *   PyOS_string_to_double, the conversion float() and the JSON decoder use;
 * - integers JSON's way (no leading zero) within their ranges: ids 1..255, the slot 0..254,
 *   counters of at most 18 digits;
 * - q within 1e-2 of unit norm, the norm summed left to right (wire._norm4), and divided by it.
 * MAX_PAYLOAD_BYTES and MAX_NAME_CHARS are the module's constants; wire.py uses the module only
 * when they equal its own.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define MAX_PAYLOAD_BYTES (64 * 1024)
#define MAX_NAME_CHARS 64
/* counters checked for duplicate keys; a state with more of them takes the full decoder */
#define MAX_DROPS 64

typedef struct {
    const char *p;
    const char *end;
} Scan;

static int is_digit(char c) { return c >= '0' && c <= '9'; }

/* the literal t (NUL-terminated) next */
static int lit(Scan *s, const char *t) {
    size_t n = strlen(t);
    if ((size_t)(s->end - s->p) < n || memcmp(s->p, t, n) != 0)
        return 0;
    s->p += n;
    return 1;
}

/* a run of digits; returns how many */
static Py_ssize_t digits(Scan *s) {
    const char *d = s->p;
    while (s->p < s->end && is_digit(*s->p))
        s->p++;
    return s->p - d;
}

/* a float of the grammar above, converted into *out (out NULL: only checked, the grammar keeps
 * it finite); 0 when there is none, -1 on a Python error */
static int flt(Scan *s, double *out) {
    const char *start = s->p;
    Scan t = *s;
    int shaped = 0;
    if (t.p < t.end && *t.p == '-')
        t.p++;
    if (t.p >= t.end)
        return 0;
    if (*t.p == '0') {
        t.p++;
    } else if (*t.p >= '1' && *t.p <= '9') {
        if (digits(&t) > 20)
            return 0;
    } else {
        return 0;
    }
    if (t.p < t.end && *t.p == '.') {
        t.p++;
        if (digits(&t) == 0)
            return 0;
        shaped = 1;
    }
    if (t.p < t.end && (*t.p == 'e' || *t.p == 'E')) {
        t.p++;
        if (t.p < t.end && *t.p == '-') {
            t.p++;
            if (digits(&t) == 0)
                return 0;
        } else {
            if (t.p < t.end && *t.p == '+')
                t.p++;
            Py_ssize_t zeros = 0;
            while (t.p < t.end && *t.p == '0') {
                t.p++;
                zeros++;
            }
            Py_ssize_t rest = digits(&t);
            if (zeros + rest == 0 || rest > 2)
                return 0;
        }
        shaped = 1;
    }
    if (!shaped)
        return 0;
    /* The conversion stops at the first character after the token, which must be in the buffer
     * (a memoryview's is not NUL-terminated): in the layout a float is always followed by ',',
     * ']' or '}', none of which continues a number. */
    if (t.p >= t.end)
        return 0;
    if (out == NULL) {
        s->p = t.p;
        return 1;
    }
    char *stop = NULL;
    double v = PyOS_string_to_double(start, &stop, NULL);
    if (v == -1.0 && PyErr_Occurred())
        return -1;
    if (stop != t.p || !isfinite(v))
        return 0;
    *out = v;
    s->p = t.p;
    return 1;
}

/* a string of printable ASCII but '"' and '\\', at most max_chars (-1: any); its text */
static int text(Scan *s, Py_ssize_t max_chars, const char **at, Py_ssize_t *len) {
    if (s->p >= s->end || *s->p != '"')
        return 0;
    const char *d = s->p + 1, *p = d;
    while (p < s->end && *p != '"') {
        unsigned char c = (unsigned char)*p;
        if (c < 0x20 || c > 0x7e || c == '\\')
            return 0;
        p++;
    }
    if (p >= s->end || (max_chars >= 0 && p - d > max_chars))
        return 0;
    *at = d;
    *len = p - d;
    s->p = p + 1;
    return 1;
}

/* an integer JSON's way (no leading zero, no sign) of at most max_digits, <= hi; into *out */
static int uint_(Scan *s, Py_ssize_t max_digits, long long hi, long long *out) {
    const char *d = s->p;
    Py_ssize_t n = digits(s);
    if (n == 0 || n > max_digits || (n > 1 && *d == '0')) {
        s->p = d;
        return 0;
    }
    long long v = 0;
    for (Py_ssize_t i = 0; i < n; i++)
        v = 10 * v + (d[i] - '0');
    if (v > hi) {
        s->p = d;
        return 0;
    }
    *out = v;
    return 1;
}

static int vid(Scan *s, long long *out) { return uint_(s, 3, 255, out) && *out >= 1; }

static int boolean(Scan *s, int *out) {
    if (lit(s, "true")) {
        *out = 1;
        return 1;
    }
    if (lit(s, "false")) {
        *out = 0;
        return 1;
    }
    return 0;
}

/* '[' f, f, ... ']' of n floats (any values wanted into out, else NULL); 0/1/-1 as flt */
static int floats(Scan *s, int n, double *out) {
    if (!lit(s, "["))
        return 0;
    for (int i = 0; i < n; i++) {
        if (i && !lit(s, ","))
            return 0;
        int r = flt(s, out ? &out[i] : NULL);
        if (r != 1)
            return r;
    }
    return lit(s, "]");
}

static int null_or_floats(Scan *s, int n) { return lit(s, "null") ? 1 : floats(s, n, NULL); }

static int ids(Scan *s) {
    long long v;
    if (!lit(s, "["))
        return 0;
    if (lit(s, "]"))
        return 1;
    do {
        if (!vid(s, &v))
            return 0;
    } while (lit(s, ","));
    return lit(s, "]");
}

static int drops(Scan *s) {
    const char *key[MAX_DROPS];
    Py_ssize_t key_len[MAX_DROPS];
    int n = 0;
    long long v;
    if (!lit(s, "{"))
        return 0;
    if (lit(s, "}"))
        return 1;
    do {
        if (n == MAX_DROPS || !text(s, -1, &key[n], &key_len[n]) || !lit(s, ":") ||
            !uint_(s, 18, 999999999999999999LL, &v))
            return 0;
        for (int i = 0; i < n; i++)
            if (key_len[i] == key_len[n] && memcmp(key[i], key[n], key_len[n]) == 0)
                return 0;
        n++;
    } while (lit(s, ","));
    return lit(s, "}");
}

/* the layout; 1 with the values filled, 0 when it is not it, -1 on a Python error */
static int layout(Scan *s, long long *id, double *stamp, const char **ms, Py_ssize_t *ms_len, double *pos,
                  double *q, int *in_air, int *healthy) {
    const char *at;
    Py_ssize_t len;
    long long slot;
    int flag, r;
    if (!lit(s, "{\"v\":1,\"vehicle_id\":") || !vid(s, id) || !lit(s, ",\"stamp_s\":"))
        return 0;
    if ((r = flt(s, stamp)) != 1)
        return r;
    if (!lit(s, ",\"mission_state\":") || !text(s, MAX_NAME_CHARS, ms, ms_len) || !lit(s, ",\"position_m\":"))
        return 0;
    if ((r = floats(s, 3, pos)) != 1)
        return r;
    if (!lit(s, ",\"velocity_m_s\":"))
        return 0;
    if ((r = floats(s, 3, NULL)) != 1)
        return r;
    if (!lit(s, ",\"q\":"))
        return 0;
    if ((r = floats(s, 4, q)) != 1)
        return r;
    if (!lit(s, ",\"reference_m\":"))
        return 0;
    if ((r = null_or_floats(s, 3)) != 1)
        return r;
    if (!lit(s, ",\"yaw_ref_rad\":"))
        return 0;
    if (!lit(s, "null") && (r = flt(s, NULL)) != 1)
        return r;
    if (!lit(s, ",\"flight_mode\":") || !text(s, MAX_NAME_CHARS, &at, &len) || !lit(s, ",\"armed\":") ||
        !boolean(s, &flag) || !lit(s, ",\"in_air\":") || !boolean(s, in_air) || !lit(s, ",\"healthy\":") ||
        !boolean(s, healthy) || !lit(s, ",\"last_error\":") || !text(s, -1, &at, &len) ||
        !lit(s, ",\"drops\":") || !drops(s) || !lit(s, ",\"formation_slot\":"))
        return 0;
    if (!lit(s, "null") && !uint_(s, 3, 254, &slot))
        return 0;
    if (!lit(s, ",\"target_lost\":") || !boolean(s, &flag) || !lit(s, ",\"peers_active\":") || !ids(s) ||
        !lit(s, ",\"peers_avoided\":") || !ids(s) || !lit(s, ",\"step_m\":"))
        return 0;
    if ((r = null_or_floats(s, 2)) != 1)
        return r;
    return lit(s, "}") && s->p == s->end;
}

static PyObject *match(PyObject *self, PyObject *arg) {
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) {
        /* not bytes-like: the full decoder says what is wrong with it */
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    PyObject *out = NULL;
    long long id;
    double stamp, pos[3], q[4];
    const char *ms;
    Py_ssize_t ms_len;
    int in_air, healthy, r = 0;
    if (view.len <= MAX_PAYLOAD_BYTES) {
        Scan s = {(const char *)view.buf, (const char *)view.buf + view.len};
        r = layout(&s, &id, &stamp, &ms, &ms_len, pos, q, &in_air, &healthy);
    }
    if (r < 0)
        goto done;
    if (r == 1) {
        /* wire._norm4: summed left to right (built without contraction into fma) */
        double norm = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
        if (fabs(norm - 1.0) <= 1e-2) {
            out = Py_BuildValue("(Lds#[ddd][dddd]OO)", id, stamp, ms, ms_len, pos[0], pos[1], pos[2],
                                q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm, in_air ? Py_True : Py_False,
                                healthy ? Py_True : Py_False);
            goto done;
        }
    }
    out = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&view);
    return out;
}

static PyMethodDef methods[] = {
    {"match", match, METH_O,
     "match(payload) -> the values of wire.PeerStateFields for a payload in flightd's own layout, "
     "else None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_peer_state_c", NULL, -1, methods};

PyMODINIT_FUNC PyInit__peer_state_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddIntConstant(m, "MAX_PAYLOAD_BYTES", MAX_PAYLOAD_BYTES) < 0 ||
        PyModule_AddIntConstant(m, "MAX_NAME_CHARS", MAX_NAME_CHARS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
