/*
 * Compiled mocap poll of one body (optional extension, built by setup.py): the usual sample of
 * flightd.vehicle.control_loop's _poll_self_mocap / _poll_target_mocap in one call. Runs on the
 * control thread, one call per body per tick.
 *
 * poll(box, monitor, track, airborne) pops the newest (sample, arrival_s) of a LatestSlot's box
 * (None when it is empty), reads the payload (sample.payload.to_bytes()) and, for a sample the
 * pure code would take, does what the pure code does, operation for operation, so both give the
 * same bits: cdr.decode_pose_values, PoseGate.check (plausibility.py), BodyMonitor.admit with
 * its LatencyMonitor and FrozenDetector (mocap_health.py) and MocapTrack.update (state.py). It
 * keeps no state of its own: it reads and writes the attributes of those Python objects, so the
 * pure code and this one run on one state. Then it returns the arrival
 * time (the same float object).
 *
 * Any other sample (a payload that does not decode, any refusal of the gate, of the frozen rule
 * or of the track, any attribute not of the type the pure code leaves there) is handed back,
 * before anything has changed: poll returns the (sample, arrival_s) item and the caller runs
 * the pure path on it (its error messages, sentences and counters are the pure code's by
 * construction).
 *
 * crosscheck(check, now_s, q_mocap, v_mocap, q_autopilot, v_autopilot) is CrossCheck.update's
 * usual tick (mocap and the autopilot agree, or telemetry is missing): it returns "" and leaves
 * the state the pure update leaves; for anything else it returns None before any change and the
 * caller runs the pure update. math.dist is the interpreter's own (called, not copied).
 *
 * configure(quat_norm_tol, max_frame_id_bytes, track_max_gap_s, track_max_speed_m_s,
 * track_max_stamp_lead_s) takes the Python modules' constants once. The module's API constant
 * (1) names this interface.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

static double quat_norm_tol = -1.0; /* < 0: not configured, every sample goes to the pure path */
static long max_frame_id_bytes = 256;
static double track_max_gap_s, track_max_speed_m_s, track_max_stamp_lead_s;

static PyObject *s_payload, *s_to_bytes, *s_pop, *s_popleft, *s_append, *s_maxlen;
static PyObject *s_gate, *s_latency, *s_frozen, *s_frozen_s, *s_frozen_for_s, *s_detail, *s_break_detail,
    *s_cand;
static PyObject *s_max_speed, *s_arena_min, *s_arena_max, *s_noise, *s_lead, *s_bridge, *s_qtol, *s_last,
    *s_last_recv, *s_jumped, *s_window, *s_seen, *s_accepted;
static PyObject *s_window_s, *s_drift, *s_extra, *s_base, *s_base_at, *s_recent;
static PyObject *s_pose, *s_since;
static PyObject *s_tau, *s_snapshot, *s_stamp_s, *s_received_s, *s_samples, *s_last_reject, *s_have_v,
    *s_older;
static PyObject *empty_str, *zero_float, *zero_int;

/* ---- reading the payload ------------------------------------------------------------------ */

static uint32_t ld_u32(const unsigned char *b, int be) {
    return be ? ((uint32_t)b[0] << 24 | (uint32_t)b[1] << 16 | (uint32_t)b[2] << 8 | (uint32_t)b[3])
              : ((uint32_t)b[3] << 24 | (uint32_t)b[2] << 16 | (uint32_t)b[1] << 8 | (uint32_t)b[0]);
}

static double ld_f64(const unsigned char *b, int be) {
    uint64_t u = 0;
    double d;
    for (int i = 0; i < 8; i++) u |= (uint64_t)b[be ? i : 7 - i] << (8 * (7 - i));
    memcpy(&d, &u, 8);
    return d;
}

/* cdr.decode_pose_values: 0 and the values for a payload it decodes, -1 for one it refuses
 * (which one and why is the pure code's to say). */
static int decode(const unsigned char *b, Py_ssize_t n, double *stamp, double p[3], double q[4]) {
    if (n < 4 + 72) return -1;
    int be;
    if (b[0] == 0 && b[1] == 1)
        be = 0;
    else if (b[0] == 0 && b[1] == 0)
        be = 1;
    else
        return -1;
    int32_t sec = (int32_t)ld_u32(b + 4, be);
    uint32_t nanosec = ld_u32(b + 8, be), strlen_ = ld_u32(b + 12, be);
    if (nanosec >= 1000000000u) return -1;
    if (strlen_ < 1 || (long)strlen_ > max_frame_id_bytes + 1) return -1;
    Py_ssize_t str_start = 16, str_end = str_start + (Py_ssize_t)strlen_;
    Py_ssize_t body_head = 12 + (Py_ssize_t)strlen_;
    Py_ssize_t pose_off = 4 + body_head + ((8 - body_head % 8) % 8), end = pose_off + 56;
    if (n < end) return -1;
    if (b[str_end - 1] != 0) return -1;
    Py_ssize_t fid_len = str_end - 1 - str_start;
    if (fid_len > 0 && memchr(b + str_start, 0, (size_t)fid_len) != NULL) return -1;
    for (Py_ssize_t i = 0; i < fid_len; i++) {
        if (b[str_start + i] >= 0x80) { /* not ASCII: ask the interpreter's own UTF-8 decoder */
            PyObject *s = PyUnicode_DecodeUTF8((const char *)b + str_start, fid_len, "strict");
            if (s == NULL) {
                PyErr_Clear();
                return -1;
            }
            Py_DECREF(s);
            break;
        }
    }
    if (n > end) {
        if (n - end > 7) return -1;
        for (Py_ssize_t i = end; i < n; i++)
            if (b[i]) return -1;
    }
    double px = ld_f64(b + pose_off, be), py = ld_f64(b + pose_off + 8, be), pz = ld_f64(b + pose_off + 16, be);
    double qx = ld_f64(b + pose_off + 24, be), qy = ld_f64(b + pose_off + 32, be);
    double qz = ld_f64(b + pose_off + 40, be), qw = ld_f64(b + pose_off + 48, be);
    if (!(isfinite(px) && isfinite(py) && isfinite(pz) && isfinite(qx) && isfinite(qy) && isfinite(qz) &&
          isfinite(qw)))
        return -1;
    double norm = sqrt(qw * qw + qx * qx + qy * qy + qz * qz);
    if (fabs(norm - 1.0) > quat_norm_tol) return -1;
    *stamp = (double)sec + (double)nanosec * 1e-9;
    p[0] = px, p[1] = py, p[2] = pz;
    q[0] = qw / norm, q[1] = qx / norm, q[2] = qy / norm, q[3] = qz / norm;
    return 0;
}

/* ---- the Python objects' state ------------------------------------------------------------ */

/* The objects' attributes are read and written through the ordinary attribute calls, never
 * their __dict__: asking for the dict would turn an instance's inline attribute values into a
 * dict, which makes every later attribute access of the Python code slower. */

/* obj.name, NULL (no error set) where it is missing. Borrowed: the object holds the value
 * (every attribute read here is a plain instance attribute), valid until it is replaced. */
static PyObject *attr(PyObject *obj, PyObject *name) {
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) {
        PyErr_Clear();
        return NULL;
    }
    Py_DECREF(v);
    return v;
}

/* obj.name as a double when it is a float (or an int the pure code compares exactly), else -1 */
static int attr_num(PyObject *d, PyObject *key, double *out) {
    PyObject *v = attr(d, key);
    if (v == NULL) return -1;
    if (PyFloat_CheckExact(v)) {
        *out = PyFloat_AS_DOUBLE(v);
        return 0;
    }
    if (PyLong_CheckExact(v)) {
        int overflow;
        long long i = PyLong_AsLongLongAndOverflow(v, &overflow);
        if (overflow || i > (1LL << 53) || i < -(1LL << 53)) return -1;
        *out = (double)i;
        return 0;
    }
    return -1;
}

/* a tuple of n exact floats: 0 and its values, else -1 */
static int ftuple(PyObject *t, Py_ssize_t n, double *out) {
    if (t == NULL || !PyTuple_CheckExact(t) || PyTuple_GET_SIZE(t) != n) return -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyTuple_GET_ITEM(t, i);
        if (!PyFloat_CheckExact(v)) return -1;
        out[i] = PyFloat_AS_DOUBLE(v);
    }
    return 0;
}

/* obj.name += 1 for an int counter */
static int attr_incr(PyObject *d, PyObject *key) {
    PyObject *v = attr(d, key);
    if (v == NULL || !PyLong_CheckExact(v)) {
        PyErr_SetString(PyExc_TypeError, "_mocap_c: a counter is not an int");
        return -1;
    }
    PyObject *one = PyLong_FromLong(1);
    if (one == NULL) return -1;
    PyObject *w = PyNumber_Add(v, one);
    Py_DECREF(one);
    if (w == NULL) return -1;
    int rc = PyObject_SetAttr(d, key, w);
    Py_DECREF(w);
    return rc;
}

static int attr_set(PyObject *d, PyObject *key, PyObject *v) { /* steals v */
    if (v == NULL) return -1;
    int rc = PyObject_SetAttr(d, key, v);
    Py_DECREF(v);
    return rc;
}

/* ---- poll ----------------------------------------------------------------------------------- */

/* the objects of one body that the poll reads and writes (new references) */
typedef struct {
    PyObject *gate, *monitor, *latency, *frozen, *track;
} Parts;

static void parts_clear(Parts *s) {
    Py_XDECREF(s->gate);
    Py_XDECREF(s->monitor);
    Py_XDECREF(s->latency);
    Py_XDECREF(s->frozen);
    Py_XDECREF(s->track);
}

/* 1: the pure code takes this sample (and the plan to commit is filled in), 0: it does not (or
 * the state is not what the pure code leaves), -1: an error is set. Changes nothing. */
typedef struct {
    double stamp, recv, p[3], q[4];
    int judge_frozen; /* the monitor has a frozen limit */
    double frozen_for_s;
    int pose_same;
    double v[3];
    int have_v;
    int seen_full; /* the replay window is full: its oldest sample leaves */
} Plan;

static int judge(Parts *s, PyObject *sample, Plan *pl, int airborne) {
    double x = pl->p[0], y = pl->p[1], z = pl->p[2];
    double qw = pl->q[0], qx = pl->q[1], qy = pl->q[2], qz = pl->q[3];
    double stamp = pl->stamp, recv = pl->recv;
    /* PoseGate._judge */
    double max_speed, noise, lead_max, bridge, qtol, lo[3], hi[3], last_recv;
    if (attr_num(s->gate, s_max_speed, &max_speed) || attr_num(s->gate, s_noise, &noise) || attr_num(s->gate, s_lead, &lead_max) ||
        attr_num(s->gate, s_bridge, &bridge) || attr_num(s->gate, s_qtol, &qtol) || attr_num(s->gate, s_last_recv, &last_recv))
        return 0;
    if (ftuple(attr(s->gate, s_arena_min), 3, lo) || ftuple(attr(s->gate, s_arena_max), 3, hi)) return 0;
    if (!isfinite(recv)) return 0; /* stamp, position and q are finite by the decode */
    double norm = sqrt(qw * qw + qx * qx + qy * qy + qz * qz);
    if (fabs(norm - 1.0) > qtol) return 0;
    if (!(lo[0] <= x && x <= hi[0] && lo[1] <= y && y <= hi[1] && lo[2] <= z && z <= hi[2])) return 0;
    PyObject *last = attr(s->gate, s_last), *jumped = attr(s->gate, s_jumped);
    PyObject *window = attr(s->gate, s_window), *seen = attr(s->gate, s_seen);
    if (last == NULL || jumped == NULL || (jumped != Py_True && jumped != Py_False) || window == NULL ||
        seen == NULL || !PySet_CheckExact(seen))
        return 0;
    double lv[8];
    if (last != Py_None) {
        if (ftuple(last, 8, lv)) return 0;
        if (lv[0] == stamp && lv[1] == x && lv[2] == y && lv[3] == z && lv[4] == qw && lv[5] == qx &&
            lv[6] == qy && lv[7] == qz)
            return 0; /* repeat */
    }
    int in = PySet_Contains(seen, sample);
    if (in < 0) return -1;
    if (in) return 0; /* replay */
    if (last != Py_None) {
        double dt = stamp - lv[0];
        if (dt == 0.0 || dt < 0.0) return 0;
        double lead = dt - (recv - last_recv);
        if (lead > lead_max) return 0;
        double dx = x - lv[1], dy = y - lv[2], dz = z - lv[3];
        double dist = sqrt(dx * dx + dy * dy + dz * dz);
        if (jumped == Py_True && dt > bridge) return 0;
        double reach = max_speed * dt + noise;
        if (dist > reach) return 0;
    }
    Py_ssize_t wlen = PyObject_Length(window);
    if (wlen < 0) return -1;
    PyObject *maxlen = PyObject_GetAttr(window, s_maxlen);
    if (maxlen == NULL) return -1;
    pl->seen_full = maxlen != Py_None && PyLong_Check(maxlen) && PyLong_AsSsize_t(maxlen) == wlen;
    Py_DECREF(maxlen);
    if (PyErr_Occurred()) return -1;
    if (attr(s->gate, s_accepted) == NULL || !PyLong_CheckExact(attr(s->gate, s_accepted))) return 0;
    /* LatencyMonitor.update's state (it never refuses) */
    double window_s, drift, base_at;
    PyObject *base = attr(s->latency, s_base), *recent = attr(s->latency, s_recent);
    if (attr_num(s->latency, s_window_s, &window_s) || attr_num(s->latency, s_drift, &drift) || attr_num(s->latency, s_base_at, &base_at) ||
        base == NULL || (base != Py_None && !PyFloat_CheckExact(base)) || recent == NULL)
        return 0;
    /* BodyMonitor.admit's frozen rule */
    PyObject *frozen_s = attr(s->monitor, s_frozen_s);
    if (frozen_s == NULL) return 0;
    pl->judge_frozen = frozen_s != Py_None;
    if (pl->judge_frozen) {
        double limit, since, pv[7];
        if (attr_num(s->monitor, s_frozen_s, &limit) || attr_num(s->frozen, s_since, &since)) return 0;
        PyObject *pose = attr(s->frozen, s_pose);
        if (pose == NULL) return 0;
        pl->pose_same = 0;
        if (pose != Py_None) {
            if (ftuple(pose, 7, pv)) return 0;
            pl->pose_same = pv[0] == x && pv[1] == y && pv[2] == z && pv[3] == qw && pv[4] == qx && pv[5] == qy &&
                            pv[6] == qz;
        }
        pl->frozen_for_s = pl->pose_same ? recv - since : 0.0;
        if (airborne && pl->frozen_for_s >= limit) return 0;
    }
    /* MocapTrack.update */
    double tau;
    if (attr_num(s->track, s_tau, &tau)) return 0;
    PyObject *snap = attr(s->track, s_snapshot), *st = attr(s->track, s_stamp_s), *rc = attr(s->track, s_received_s);
    PyObject *hv = attr(s->track, s_have_v), *older = attr(s->track, s_older);
    if (snap == NULL || st == NULL || rc == NULL || hv == NULL || (hv != Py_True && hv != Py_False) ||
        older == NULL || attr(s->track, s_samples) == NULL || !PyLong_CheckExact(attr(s->track, s_samples)))
        return 0;
    if ((st != Py_None && !PyFloat_CheckExact(st)) || (rc != Py_None && !PyFloat_CheckExact(rc))) return 0;
    if (st != Py_None && rc == Py_None) return 0; /* not a state the pure code leaves */
    double st_v = st != Py_None ? PyFloat_AS_DOUBLE(st) : 0.0;
    if (st != Py_None) {
        double rc_v = PyFloat_AS_DOUBLE(rc);
        if (stamp == st_v || stamp < st_v) return 0;
        double lead = (stamp - st_v) - (recv - rc_v);
        if (lead > track_max_stamp_lead_s) return 0;
    }
    double v[3] = {0.0, 0.0, 0.0}, p0[3];
    pl->have_v = hv == Py_True;
    if (snap != Py_None) {
        if (!PyTuple_CheckExact(snap) || PyTuple_GET_SIZE(snap) != 3) return 0;
        if (ftuple(PyTuple_GET_ITEM(snap, 0), 3, p0) || ftuple(PyTuple_GET_ITEM(snap, 2), 3, v)) return 0;
    }
    if (snap != Py_None && st != Py_None) {
        double dt = stamp - st_v;
        double dx = x - p0[0], dy = y - p0[1], dz = z - p0[2];
        double jump = sqrt(dx * dx + dy * dy + dz * dz);
        if (dt <= track_max_gap_s && jump / dt > track_max_speed_m_s) return 0;
        double raw[3] = {dx / dt, dy / dt, dz / dt};
        if (dt > track_max_gap_s || !pl->have_v) {
            if (dt <= track_max_gap_s) {
                v[0] = raw[0], v[1] = raw[1], v[2] = raw[2];
            } else {
                v[0] = v[1] = v[2] = 0.0;
            }
            pl->have_v = dt <= track_max_gap_s;
        } else {
            double a = dt / (tau + dt);
            v[0] = v[0] + a * (raw[0] - v[0]);
            v[1] = v[1] + a * (raw[1] - v[1]);
            v[2] = v[2] + a * (raw[2] - v[2]);
        }
    }
    pl->v[0] = v[0], pl->v[1] = v[1], pl->v[2] = v[2];
    return 1;
}

/* a tuple of n new floats */
static PyObject *floats(const double *v, Py_ssize_t n) {
    PyObject *t = PyTuple_New(n);
    if (t == NULL) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

/* the latency monitor's deque: r[i] as (recv_s, offset_s) */
static int recent_at(PyObject *r, Py_ssize_t i, double *recv_s, double *off_s) {
    PyObject *e = PySequence_GetItem(r, i);
    if (e == NULL) return -1;
    double v[2];
    int bad = ftuple(e, 2, v);
    Py_DECREF(e);
    if (bad) {
        PyErr_SetString(PyExc_TypeError, "_mocap_c: a latency entry is not two floats");
        return -1;
    }
    *recv_s = v[0], *off_s = v[1];
    return 0;
}

static PyObject *call0(PyObject *obj, PyObject *name) {
    PyObject *args[1] = {obj};
    return PyObject_VectorcallMethod(name, args, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
}

static PyObject *call1(PyObject *obj, PyObject *name, PyObject *arg) {
    PyObject *args[2] = {obj, arg};
    return PyObject_VectorcallMethod(name, args, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
}

static int call_void(PyObject *r) {
    if (r == NULL) return -1;
    Py_DECREF(r);
    return 0;
}

/* Everything the pure code changes for a sample it takes, in its order. */
static int commit(Parts *s, PyObject *sample, PyObject *stamp_o, PyObject *recv_o, PyObject *p_t, PyObject *q_t,
                  Plan *pl) {
    /* PoseGate._judge's acceptance and check's detail */
    if (PyObject_SetAttr(s->gate, s_jumped, Py_False) || PyObject_SetAttr(s->gate, s_last, sample) ||
        PyObject_SetAttr(s->gate, s_last_recv, recv_o))
        return -1;
    PyObject *window = attr(s->gate, s_window), *seen = attr(s->gate, s_seen);
    if (pl->seen_full) {
        PyObject *old = PySequence_GetItem(window, 0);
        if (old == NULL) return -1;
        int rc = PySet_Discard(seen, old);
        Py_DECREF(old);
        if (rc < 0) return -1;
    }
    if (call_void(call1(window, s_append, sample)) || PySet_Add(seen, sample) || attr_incr(s->gate, s_accepted) ||
        PyObject_SetAttr(s->gate, s_detail, empty_str))
        return -1;
    /* BodyMonitor.admit */
    if (PyObject_SetAttr(s->monitor, s_break_detail, empty_str) || PyObject_SetAttr(s->monitor, s_cand, Py_None) ||
        PyObject_SetAttr(s->monitor, s_detail, empty_str))
        return -1;
    /* LatencyMonitor.update */
    double off = pl->recv - pl->stamp, base_at = 0.0, drift = 0.0, window_s = 0.0, base;
    PyObject *base_o = attr(s->latency, s_base), *r = attr(s->latency, s_recent);
    if (attr_num(s->latency, s_base_at, &base_at) || attr_num(s->latency, s_drift, &drift) || attr_num(s->latency, s_window_s, &window_s)) {
        PyErr_SetString(PyExc_TypeError, "_mocap_c: the latency monitor changed during the poll");
        return -1;
    }
    PyObject *off_o = PyFloat_FromDouble(off);
    if (off_o == NULL) return -1;
    if (base_o == Py_None) {
        base = off;
        Py_INCREF(off_o);
        if (attr_set(s->latency, s_base, off_o)) goto fail_off;
    } else {
        double d = pl->recv - base_at;
        double a = PyFloat_AS_DOUBLE(base_o) + drift * (d > 0.0 ? d : 0.0);
        base = off < a ? off : a;
        if (off < a) {
            Py_INCREF(off_o);
            if (attr_set(s->latency, s_base, off_o)) goto fail_off;
        } else if (attr_set(s->latency, s_base, PyFloat_FromDouble(a))) {
            goto fail_off;
        }
    }
    if (PyObject_SetAttr(s->latency, s_base_at, recv_o)) goto fail_off;
    for (;;) {
        Py_ssize_t n = PyObject_Length(r);
        if (n < 0) goto fail_off;
        if (n == 0) break;
        double er, eo;
        if (recent_at(r, -1, &er, &eo)) goto fail_off;
        if (!(eo >= off)) break;
        if (call_void(call0(r, s_pop))) goto fail_off;
    }
    PyObject *entry = PyTuple_Pack(2, recv_o, off_o);
    Py_DECREF(off_o);
    if (entry == NULL) return -1;
    int rc = call_void(call1(r, s_append, entry));
    Py_DECREF(entry);
    if (rc) return -1;
    double head_recv, head_off;
    for (;;) {
        if (recent_at(r, 0, &head_recv, &head_off)) return -1;
        if (!(head_recv < pl->recv - window_s)) break;
        if (call_void(call0(r, s_popleft))) return -1;
    }
    double extra = head_off - base;
    if (attr_set(s->latency, s_extra, PyFloat_FromDouble(extra > 0.0 ? extra : 0.0))) return -1;
    /* FrozenDetector.update */
    if (pl->judge_frozen) {
        if (pl->pose_same) {
            if (attr_set(s->monitor, s_frozen_for_s, PyFloat_FromDouble(pl->frozen_for_s))) return -1;
        } else {
            double pose[7] = {pl->p[0], pl->p[1], pl->p[2], pl->q[0], pl->q[1], pl->q[2], pl->q[3]};
            if (attr_set(s->frozen, s_pose, floats(pose, 7)) || PyObject_SetAttr(s->frozen, s_since, recv_o) ||
                PyObject_SetAttr(s->monitor, s_frozen_for_s, zero_float))
                return -1;
        }
    }
    /* MocapTrack.update */
    PyObject *v_t = floats(pl->v, 3);
    if (v_t == NULL) return -1;
    PyObject *snap = PyTuple_Pack(3, p_t, q_t, v_t);
    Py_DECREF(v_t);
    if (attr_set(s->track, s_snapshot, snap) || PyObject_SetAttr(s->track, s_last_reject, empty_str) ||
        PyObject_SetAttr(s->track, s_older, zero_int) || PyObject_SetAttr(s->track, s_have_v, pl->have_v ? Py_True : Py_False) ||
        PyObject_SetAttr(s->track, s_stamp_s, stamp_o) || PyObject_SetAttr(s->track, s_received_s, recv_o) ||
        attr_incr(s->track, s_samples))
        return -1;
    return 0;
fail_off:
    Py_DECREF(off_o);
    return -1;
}

static PyObject *poll(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "poll(box, monitor, track, airborne)");
        return NULL;
    }
    PyObject *box = args[0], *monitor = args[1], *track = args[2];
    int airborne = PyObject_IsTrue(args[3]);
    if (airborne < 0) return NULL;
    Py_ssize_t n = PyObject_Length(box);
    if (n < 0) return NULL;
    if (n == 0) Py_RETURN_NONE;
    PyObject *item = call0(box, s_pop);
    if (item == NULL) {
        if (!PyErr_ExceptionMatches(PyExc_IndexError)) return NULL;
        PyErr_Clear(); /* taken meanwhile: the pure take() says None too */
        Py_RETURN_NONE;
    }
    /* from here on: the item, or (for the usual sample) its arrival time */
    if (quat_norm_tol < 0.0 || !PyTuple_CheckExact(item) || PyTuple_GET_SIZE(item) != 2 ||
        !PyFloat_CheckExact(PyTuple_GET_ITEM(item, 1)))
        return item;
    PyObject *recv_o = PyTuple_GET_ITEM(item, 1);
    PyObject *payload = PyObject_GetAttr(PyTuple_GET_ITEM(item, 0), s_payload);
    if (payload == NULL) {
        PyErr_Clear();
        return item;
    }
    PyObject *data = call0(payload, s_to_bytes);
    Py_DECREF(payload);
    if (data == NULL) {
        PyErr_Clear();
        return item;
    }
    Plan pl;
    pl.recv = PyFloat_AS_DOUBLE(recv_o);
    int ok = PyBytes_CheckExact(data) &&
             decode((const unsigned char *)PyBytes_AS_STRING(data), PyBytes_GET_SIZE(data), &pl.stamp, pl.p, pl.q) ==
                 0;
    Py_DECREF(data);
    if (!ok) return item;
    Parts s = {NULL, NULL, NULL, NULL, NULL};
    PyObject *gate = NULL, *lat = NULL, *frz = NULL, *sample = NULL, *stamp_o = NULL, *p_t = NULL, *q_t = NULL;
    PyObject *result = NULL;
    s.monitor = Py_NewRef(monitor);
    s.track = Py_NewRef(track);
    gate = attr(monitor, s_gate), lat = attr(monitor, s_latency), frz = attr(monitor, s_frozen);
    if (gate == NULL || lat == NULL || frz == NULL) goto decline;
    s.gate = Py_NewRef(gate), s.latency = Py_NewRef(lat), s.frozen = Py_NewRef(frz);
    /* the sample as the gate keeps it: (stamp, x, y, z, qw, qx, qy, qz) */
    stamp_o = PyFloat_FromDouble(pl.stamp);
    p_t = floats(pl.p, 3);
    q_t = floats(pl.q, 4);
    sample = PyTuple_New(8);
    if (stamp_o == NULL || p_t == NULL || q_t == NULL || sample == NULL) goto error;
    Py_INCREF(stamp_o);
    PyTuple_SET_ITEM(sample, 0, stamp_o);
    for (int i = 0; i < 3; i++) {
        Py_INCREF(PyTuple_GET_ITEM(p_t, i));
        PyTuple_SET_ITEM(sample, 1 + i, PyTuple_GET_ITEM(p_t, i));
    }
    for (int i = 0; i < 4; i++) {
        Py_INCREF(PyTuple_GET_ITEM(q_t, i));
        PyTuple_SET_ITEM(sample, 4 + i, PyTuple_GET_ITEM(q_t, i));
    }
    int j = judge(&s, sample, &pl, airborne);
    if (j < 0) goto error;
    if (j == 0) goto decline;
    if (commit(&s, sample, stamp_o, recv_o, p_t, q_t, &pl)) goto error;
    Py_INCREF(recv_o);
    result = recv_o;
    Py_DECREF(item);
    goto done;
decline:
    result = item;
    goto done;
error:
    Py_DECREF(item);
done:
    Py_XDECREF(sample);
    Py_XDECREF(stamp_o);
    Py_XDECREF(p_t);
    Py_XDECREF(q_t);
    parts_clear(&s);
    return result;
}

/* ---- the cross-check's usual tick ---------------------------------------------------------- */

static PyObject *s_tilt_deg, *s_velocity_m_s, *s_since_s_cc, *math_dist;

/* quaternion.body_z_wxyz of a 4-tuple of floats: 0, or -1 for anything else */
static int body_z(PyObject *q, double out[3]) {
    double v[4];
    if (ftuple(q, 4, v)) return -1;
    double w = v[0], x = v[1], y = v[2], z = v[3];
    out[0] = 2.0 * (x * z + w * y);
    out[1] = 2.0 * (y * z - w * x);
    out[2] = 1.0 - 2.0 * (x * x + y * y);
    return 0;
}

/* mocap_health.tilt_between_deg: 0 and the angle, -1 for inputs it does not take as they are */
static int tilt_between(PyObject *qa, PyObject *qb, double *deg) {
    double a[3], b[3];
    if (body_z(qa, a) || body_z(qb, b)) return -1;
    double cx = a[1] * b[2] - a[2] * b[1], cy = a[2] * b[0] - a[0] * b[2], cz = a[0] * b[1] - a[1] * b[0];
    double yy = sqrt(cx * cx + cy * cy + cz * cz), xx = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    if (!isfinite(yy) || !isfinite(xx)) return -1; /* math.atan2's special cases: the pure code */
    double r;
    if (yy == 0.0) /* math.atan2's own branch for a zero y */
        r = copysign(1.0, xx) == 1.0 ? copysign(0.0, yy) : copysign(Py_MATH_PI, yy);
    else
        r = atan2(yy, xx);
    *deg = r * (180.0 / Py_MATH_PI); /* math.degrees */
    return 0;
}

static PyObject *tilt_deg(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    double d;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "tilt_deg(q_a, q_b)");
        return NULL;
    }
    if (tilt_between(args[0], args[1], &d)) Py_RETURN_NONE;
    return PyFloat_FromDouble(d);
}

/* CrossCheck.update when mocap and the autopilot agree (or telemetry is missing): "" and the
 * state the pure code leaves; None for anything else, before any change (the pure code runs). */
static PyObject *crosscheck(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "crosscheck(check, now_s, q_mocap, v_mocap, q_autopilot, v_autopilot)");
        return NULL;
    }
    /* the caller holds every argument for the call */
    PyObject *d = args[0], *q_m = args[2], *v_m = args[3], *q_ap = args[4], *v_ap = args[5];
    double lim_tilt, lim_v;
    if (attr_num(d, s_tilt_deg, &lim_tilt) || attr_num(d, s_velocity_m_s, &lim_v) || attr(d, s_since_s_cc) == NULL ||
        attr(d, s_detail) == NULL)
        goto decline;
    if (q_ap != Py_None) {
        double tilt;
        if (tilt_between(q_m, q_ap, &tilt) || !(tilt <= lim_tilt)) goto decline;
    }
    if (v_ap != Py_None) {
        if (!PyTuple_CheckExact(v_m) || !PyTuple_CheckExact(v_ap)) goto decline;
        PyObject *pair[2] = {v_m, v_ap};
        PyObject *dv = PyObject_Vectorcall(math_dist, pair, 2, NULL);
        if (dv == NULL) {
            PyErr_Clear();
            goto decline;
        }
        int ok = PyFloat_CheckExact(dv) && PyFloat_AS_DOUBLE(dv) <= lim_v;
        Py_DECREF(dv);
        if (!ok) goto decline;
    }
    if (PyObject_SetAttr(d, s_since_s_cc, Py_None) || PyObject_SetAttr(d, s_detail, empty_str)) return NULL;
    return Py_NewRef(empty_str);
decline:
    Py_RETURN_NONE;
}

static PyObject *configure(PyObject *self, PyObject *args) {
    double tol, gap, speed, lead;
    long fid;
    if (!PyArg_ParseTuple(args, "dlddd", &tol, &fid, &gap, &speed, &lead)) return NULL;
    if (!(tol >= 0.0) || fid < 0) {
        PyErr_SetString(PyExc_ValueError, "configure: bad constants");
        return NULL;
    }
    quat_norm_tol = tol, max_frame_id_bytes = fid;
    track_max_gap_s = gap, track_max_speed_m_s = speed, track_max_stamp_lead_s = lead;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"poll", (PyCFunction)(void (*)(void))poll, METH_FASTCALL,
     "poll(box, monitor, track, airborne): None (no sample), the arrival time (the usual sample, "
     "taken), or the (sample, arrival_s) item for the pure path."},
    {"crosscheck", (PyCFunction)(void (*)(void))crosscheck, METH_FASTCALL,
     "crosscheck(check, now_s, q_mocap, v_mocap, q_autopilot, v_autopilot): CrossCheck.update's "
     "\"\" when the two agree, else None (the pure update to run)."},
    {"tilt_deg", (PyCFunction)(void (*)(void))tilt_deg, METH_FASTCALL,
     "tilt_deg(q_a, q_b): tilt_between_deg of two 4-tuples of floats (None for other inputs)."},
    {"configure", configure, METH_VARARGS,
     "configure(quat_norm_tol, max_frame_id_bytes, track_max_gap_s, track_max_speed_m_s, "
     "track_max_stamp_lead_s)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_mocap_c", "Compiled mocap poll of flightd.", -1,
                                    methods};

#define INTERN(var, text)                                                                                        \
    if ((var = PyUnicode_InternFromString(text)) == NULL) return NULL

PyMODINIT_FUNC PyInit__mocap_c(void) {
    INTERN(s_payload, "payload");
    INTERN(s_to_bytes, "to_bytes");
    INTERN(s_pop, "pop");
    INTERN(s_popleft, "popleft");
    INTERN(s_append, "append");
    INTERN(s_maxlen, "maxlen");
    INTERN(s_gate, "gate");
    INTERN(s_latency, "latency");
    INTERN(s_frozen, "frozen");
    INTERN(s_frozen_s, "frozen_s");
    INTERN(s_frozen_for_s, "frozen_for_s");
    INTERN(s_detail, "detail");
    INTERN(s_break_detail, "break_detail");
    INTERN(s_cand, "_cand");
    INTERN(s_max_speed, "max_speed_m_s");
    INTERN(s_arena_min, "arena_min_m");
    INTERN(s_arena_max, "arena_max_m");
    INTERN(s_noise, "position_noise_m");
    INTERN(s_lead, "max_stamp_lead_s");
    INTERN(s_bridge, "bridge_s");
    INTERN(s_qtol, "quat_norm_tol");
    INTERN(s_last, "_last");
    INTERN(s_last_recv, "_last_recv_s");
    INTERN(s_jumped, "_jumped");
    INTERN(s_window, "_window");
    INTERN(s_seen, "_seen");
    INTERN(s_accepted, "accepted");
    INTERN(s_window_s, "window_s");
    INTERN(s_drift, "drift_per_s");
    INTERN(s_extra, "extra_s");
    INTERN(s_base, "_base");
    INTERN(s_base_at, "_base_at_s");
    INTERN(s_recent, "_recent");
    INTERN(s_pose, "_pose");
    INTERN(s_since, "_since_s");
    INTERN(s_tau, "velocity_tau_s");
    INTERN(s_snapshot, "snapshot");
    INTERN(s_stamp_s, "stamp_s");
    INTERN(s_received_s, "received_s");
    INTERN(s_samples, "samples");
    INTERN(s_last_reject, "last_reject");
    INTERN(s_have_v, "_have_velocity");
    INTERN(s_older, "_older");
    INTERN(s_tilt_deg, "tilt_deg");
    INTERN(s_velocity_m_s, "velocity_m_s");
    INTERN(s_since_s_cc, "_since_s");
    PyObject *math = PyImport_ImportModule("math");
    if (math == NULL) return NULL;
    math_dist = PyObject_GetAttrString(math, "dist");
    Py_DECREF(math);
    if (math_dist == NULL) return NULL;
    if ((empty_str = PyUnicode_FromString("")) == NULL || (zero_float = PyFloat_FromDouble(0.0)) == NULL ||
        (zero_int = PyLong_FromLong(0)) == NULL)
        return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL) return NULL;
    /* control_loop.py uses only a build of its own API (a stale build of an older source is skipped) */
    if (PyModule_AddIntConstant(mod, "API", 1) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
