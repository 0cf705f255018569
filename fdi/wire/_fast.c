/* Fast paths of fdi.wire's validating decoder, for payloads that are valid.
 *
 * Each function walks the msgpack-decoded maps of one message kind and either returns
 * its columns, when every rule of the Python decoder holds and every number is one the
 * Python decoder converts the same way, or None. None is not a verdict: the Python
 * decoder (fdi/wire/codec.py, the reference) then decodes the payload itself and gives
 * the result or the reason for the rejection. The fast path is conservative: it accepts
 * only floats where the schema takes floats or ints, so what it accepts the reference
 * accepts, with the same numbers (tests/test_wire_fast.py holds the two together on
 * valid, mutated and hostile payloads).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* A growable byte buffer that becomes a bytearray. */
typedef struct {
    char *data;
    Py_ssize_t len, cap;
} out_t;

static int put(out_t *o, const void *src, Py_ssize_t n) {
    if (o->len + n > o->cap) {
        Py_ssize_t cap = o->cap ? o->cap : 64;
        while (cap < o->len + n) {
            cap *= 2;
        }
        char *data = PyMem_Realloc(o->data, (size_t)cap);
        if (data == NULL) {
            PyErr_NoMemory();
            return -1;
        }
        o->data = data;
        o->cap = cap;
    }
    memcpy(o->data + o->len, src, (size_t)n);
    o->len += n;
    return 0;
}

/* An exact int in [lo, hi] into *v; 0 if it is not one. */
static int int_in(PyObject *x, long long lo, long long hi, long long *v) {
    if (x == NULL || !PyLong_CheckExact(x)) {
        return 0;
    }
    int overflow = 0;
    const long long val = PyLong_AsLongLongAndOverflow(x, &overflow);
    if (overflow || (val == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    if (val < lo || val > hi) {
        return 0;
    }
    *v = val;
    return 1;
}

/* An exact list [x, y] of two finite floats, appended to o; 0 if it is not one. */
static int pair_into(PyObject *x, out_t *o, int *err) {
    if (x == NULL || !PyList_CheckExact(x) || PyList_GET_SIZE(x) != 2) {
        return 0;
    }
    double xy[2];
    for (int k = 0; k < 2; k++) {
        PyObject *e = PyList_GET_ITEM(x, k);
        if (!PyFloat_CheckExact(e)) {
            return 0;
        }
        xy[k] = PyFloat_AS_DOUBLE(e);
        if (!isfinite(xy[k])) {
            return 0;
        }
    }
    if (put(o, xy, sizeof xy) < 0) {
        *err = 1;
        return 0;
    }
    return 1;
}

static PyObject *field(PyObject *obj, const char *name) {
    return PyDict_GetItemString(obj, name); /* borrowed; NULL if absent */
}

/* tx_batch(objs, id_limit, version, max_hops) -> 8 bytearrays or None
 *
 * The columns of fdi.wire.codec._tx_batch for the list of tx maps objs: (src, seq, tick,
 * applied) as int64 (4, P); (has_applied, has_hops) as bool (2, P); p then vel as float64
 * (2P, 2); row offsets as intp (P + 1); nbr as intp (M); nbr_p then nbr_v as float64
 * (2M, 2); flagged as bool (M); hops as int64 (M). None where any rule does not plainly
 * hold.
 */
static PyObject *tx_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "tx_batch takes 4 arguments");
        return NULL;
    }
    PyObject *objs = args[0];
    const long long id_limit = PyLong_AsLongLong(args[1]);
    const long long version = PyLong_AsLongLong(args[2]);
    const long long max_hops = PyLong_AsLongLong(args[3]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (!PyList_CheckExact(objs)) {
        Py_RETURN_NONE;
    }
    const Py_ssize_t P = PyList_GET_SIZE(objs);
    out_t scal[4], given[2], states_p = {0}, states_v = {0}, rows = {0}, ids = {0};
    out_t tab_p = {0}, tab_v = {0}, flags = {0}, hops = {0};
    memset(scal, 0, sizeof scal);
    memset(given, 0, sizeof given);
    int err = 0, ok = 1;
    Py_ssize_t total = 0;
    if (put(&rows, &total, sizeof total) < 0) {
        err = 1;
    }
    for (Py_ssize_t e = 0; ok && !err && e < P; e++) {
        PyObject *obj = PyList_GET_ITEM(objs, e);
        long long ver, src, seq, tick, applied, hop;
        if (!PyDict_CheckExact(obj) || !int_in(field(obj, "v"), version, version, &ver)) {
            ok = 0;
            break;
        }
        PyObject *kind = field(obj, "type");
        if (kind == NULL || !PyUnicode_CheckExact(kind) ||
            PyUnicode_CompareWithASCIIString(kind, "tx") != 0) {
            ok = 0;
            break;
        }
        PyObject *nbr = field(obj, "nbr"), *nbr_p = field(obj, "nbr_p");
        PyObject *nbr_v = field(obj, "nbr_v"), *flagged = field(obj, "flagged");
        if (!int_in(field(obj, "src"), 0, id_limit - 1, &src) ||
            !int_in(field(obj, "seq"), 0, INT64_MAX, &seq) ||
            !int_in(field(obj, "tick"), 0, INT64_MAX, &tick) ||
            !pair_into(field(obj, "p"), &states_p, &err) ||
            !pair_into(field(obj, "vel"), &states_v, &err) || nbr == NULL ||
            !PyList_CheckExact(nbr)) {
            ok = 0;
            break;
        }
        const Py_ssize_t m = PyList_GET_SIZE(nbr);
        if (nbr_p == NULL || !PyList_CheckExact(nbr_p) || PyList_GET_SIZE(nbr_p) != m ||
            nbr_v == NULL || !PyList_CheckExact(nbr_v) || PyList_GET_SIZE(nbr_v) != m ||
            flagged == NULL || !PyList_CheckExact(flagged) || PyList_GET_SIZE(flagged) != m) {
            ok = 0;
            break;
        }
        PyObject *app = field(obj, "applied");
        const char has_applied = app != NULL;
        applied = tick - 1;
        if (has_applied && !int_in(app, -1, tick - 1, &applied)) {
            ok = 0;
            break;
        }
        PyObject *hop_list = field(obj, "hops");
        const char has_hops = hop_list != NULL;
        if (has_hops && (!PyList_CheckExact(hop_list) || PyList_GET_SIZE(hop_list) != m)) {
            ok = 0;
            break;
        }
        long long last = -1;
        for (Py_ssize_t i = 0; ok && !err && i < m; i++) {
            long long id;
            if (!int_in(PyList_GET_ITEM(nbr, i), 0, id_limit - 1, &id) || id <= last ||
                id == src) {
                ok = 0;
                break;
            }
            last = id;
            const Py_ssize_t id_p = (Py_ssize_t)id;
            PyObject *f = PyList_GET_ITEM(flagged, i);
            if (f != Py_True && f != Py_False) {
                ok = 0;
                break;
            }
            const char flag = f == Py_True;
            hop = 0;
            if (has_hops && (!int_in(PyList_GET_ITEM(hop_list, i), 0, max_hops, &hop) ||
                             (hop > 0 && !flag))) {
                ok = 0;
                break;
            }
            if (!pair_into(PyList_GET_ITEM(nbr_p, i), &tab_p, &err) ||
                !pair_into(PyList_GET_ITEM(nbr_v, i), &tab_v, &err)) {
                ok = 0;
                break;
            }
            int64_t hop64 = hop;
            if (put(&ids, &id_p, sizeof id_p) < 0 || put(&flags, &flag, 1) < 0 ||
                put(&hops, &hop64, sizeof hop64) < 0) {
                err = 1;
            }
        }
        if (!ok || err) {
            break;
        }
        total += m;
        const int64_t s4[4] = {src, seq, tick, applied};
        for (int k = 0; k < 4; k++) {
            if (put(&scal[k], &s4[k], sizeof s4[k]) < 0) {
                err = 1;
            }
        }
        if (put(&given[0], &has_applied, 1) < 0 || put(&given[1], &has_hops, 1) < 0 ||
            put(&rows, &total, sizeof total) < 0) {
            err = 1;
        }
    }
    PyObject *result = NULL;
    if (!err && ok) {
        /* (4, P) and (2, P) row-major: the per-field columns one after the other; the
         * states and the table likewise. */
        out_t *parts[8][4] = {
            {&scal[0], &scal[1], &scal[2], &scal[3]},
            {&given[0], &given[1], NULL, NULL},
            {&states_p, &states_v, NULL, NULL},
            {&rows, NULL, NULL, NULL},
            {&ids, NULL, NULL, NULL},
            {&tab_p, &tab_v, NULL, NULL},
            {&flags, NULL, NULL, NULL},
            {&hops, NULL, NULL, NULL},
        };
        result = PyTuple_New(8);
        for (int c = 0; result != NULL && c < 8; c++) {
            Py_ssize_t len = 0;
            for (int k = 0; k < 4 && parts[c][k]; k++) {
                len += parts[c][k]->len;
            }
            PyObject *ba = PyByteArray_FromStringAndSize(NULL, len);
            if (ba == NULL) {
                Py_CLEAR(result);
                break;
            }
            char *dst = PyByteArray_AS_STRING(ba);
            for (int k = 0; k < 4 && parts[c][k]; k++) {
                if (parts[c][k]->len) {
                    memcpy(dst, parts[c][k]->data, (size_t)parts[c][k]->len);
                }
                dst += parts[c][k]->len;
            }
            PyTuple_SET_ITEM(result, c, ba);
        }
    }
    out_t *all[14] = {&scal[0], &scal[1], &scal[2], &scal[3], &given[0], &given[1], &states_p,
                      &states_v, &rows, &ids, &tab_p, &tab_v, &flags, &hops};
    for (int k = 0; k < 14; k++) {
        PyMem_Free(all[k]->data);
    }
    if (err) {
        Py_XDECREF(result);
        return NULL;
    }
    if (!ok) {
        Py_RETURN_NONE;
    }
    return result;
}

enum { S_COUNT, S_TICK_REF, S_ID, S_FLOAT, S_VEC2, S_MAT2, S_FLOATS, S_IDS, S_COUNTS,
       S_BOOLS, S_INFO };

/* A bytearray of the n bytes at data. */
static PyObject *bytes_of(const void *data, Py_ssize_t n) {
    return PyByteArray_FromStringAndSize(n ? (const char *)data : NULL, n);
}

/* One field of from_map: a new reference to its value, Py_None (new) to decline, or
 * NULL on a Python error. *len is the field's length where it has one. */
static PyObject *field_value(PyObject *x, int spec, long long id_limit, Py_ssize_t *len) {
    long long v;
    *len = -1;
    switch (spec) {
    case S_COUNT:
        return int_in(x, 0, INT64_MAX, &v) ? PyLong_FromLongLong(v) : Py_NewRef(Py_None);
    case S_TICK_REF:
        return int_in(x, -1, INT64_MAX, &v) ? PyLong_FromLongLong(v) : Py_NewRef(Py_None);
    case S_ID:
        return int_in(x, 0, id_limit - 1, &v) ? PyLong_FromLongLong(v) : Py_NewRef(Py_None);
    case S_FLOAT:
        if (PyFloat_CheckExact(x) && isfinite(PyFloat_AS_DOUBLE(x))) {
            return Py_NewRef(x);
        }
        return Py_NewRef(Py_None);
    case S_INFO:
        if (PyDict_CheckExact(x) && PyDict_GET_SIZE(x) == 0) {
            return PyDict_New();
        }
        return Py_NewRef(Py_None);
    default:
        break;
    }
    if (!PyList_CheckExact(x)) {
        return Py_NewRef(Py_None);
    }
    const Py_ssize_t n = PyList_GET_SIZE(x);
    if (spec == S_VEC2 && n != 2) {
        return Py_NewRef(Py_None);
    }
    out_t o = {0};
    int err = 0, ok = 1;
    for (Py_ssize_t i = 0; ok && !err && i < n; i++) {
        PyObject *e = PyList_GET_ITEM(x, i);
        if (spec == S_MAT2) {
            ok = pair_into(e, &o, &err);
        } else if (spec == S_IDS || spec == S_COUNTS) {
            ok = int_in(e, 0, spec == S_IDS ? id_limit - 1 : INT64_MAX, &v);
            if (ok) {
                if (spec == S_IDS) {
                    const Py_ssize_t id = (Py_ssize_t)v;
                    err = put(&o, &id, sizeof id) < 0;
                } else {
                    const int64_t c = v;
                    err = put(&o, &c, sizeof c) < 0;
                }
            }
        } else if (spec == S_BOOLS) {
            ok = e == Py_True || e == Py_False;
            const char b = e == Py_True;
            err = ok && put(&o, &b, 1) < 0;
        } else {
            ok = PyFloat_CheckExact(e) && isfinite(PyFloat_AS_DOUBLE(e));
            if (ok) {
                const double d = PyFloat_AS_DOUBLE(e);
                err = put(&o, &d, sizeof d) < 0;
            }
        }
    }
    PyObject *out = NULL;
    if (err) {
        out = NULL;
    } else if (!ok) {
        out = Py_NewRef(Py_None);
    } else {
        out = bytes_of(o.data, o.len);
        *len = n;
    }
    PyMem_Free(o.data);
    return out;
}

/* from_map(obj, kind, fields, id_limit, version) -> tuple or None
 *
 * The fields of a schema-driven message (fdi.wire.codec._from_map, every kind but tx,
 * rx and ctl) where every rule plainly holds: fields is a tuple of (wire name, spec
 * code, dim index or -1, optional). Per field, in order: None where an optional field is
 * absent; a Python int or float for scalars; a bytearray of float64, intp, int64 or
 * bool for arrays; {} for an empty info map. Fields of one dim have one length. None
 * where anything does not plainly hold.
 */
static PyObject *from_map(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "from_map takes 5 arguments");
        return NULL;
    }
    PyObject *obj = args[0], *kind = args[1], *fields = args[2];
    const long long id_limit = PyLong_AsLongLong(args[3]);
    const long long version = PyLong_AsLongLong(args[4]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    long long ver;
    if (!PyDict_CheckExact(obj) || !int_in(field(obj, "v"), version, version, &ver) ||
        !PyTuple_CheckExact(fields)) {
        Py_RETURN_NONE;
    }
    PyObject *type = field(obj, "type");
    if (type == NULL || !PyUnicode_CheckExact(type) || !PyUnicode_CheckExact(kind) ||
        PyUnicode_Compare(type, kind) != 0) {
        if (PyErr_Occurred()) {
            return NULL;
        }
        Py_RETURN_NONE;
    }
    const Py_ssize_t F = PyTuple_GET_SIZE(fields);
    Py_ssize_t dims[8];
    for (int d = 0; d < 8; d++) {
        dims[d] = -1;
    }
    PyObject *out = PyTuple_New(F);
    if (out == NULL) {
        return NULL;
    }
    for (Py_ssize_t i = 0; i < F; i++) {
        PyObject *f = PyTuple_GET_ITEM(fields, i);
        if (!PyTuple_CheckExact(f) || PyTuple_GET_SIZE(f) != 4) {
            Py_DECREF(out);
            PyErr_SetString(PyExc_TypeError, "fields: need (name, spec, dim, optional)");
            return NULL;
        }
        const long spec = PyLong_AsLong(PyTuple_GET_ITEM(f, 1));
        const long dim = PyLong_AsLong(PyTuple_GET_ITEM(f, 2));
        const int optional = PyObject_IsTrue(PyTuple_GET_ITEM(f, 3));
        if (PyErr_Occurred() || dim >= 8 || optional < 0) {
            Py_DECREF(out);
            if (!PyErr_Occurred()) {
                PyErr_SetString(PyExc_ValueError, "fields: dim index above 7");
            }
            return NULL;
        }
        PyObject *x = PyDict_GetItemWithError(obj, PyTuple_GET_ITEM(f, 0));
        if (x == NULL) {
            if (PyErr_Occurred()) {
                Py_DECREF(out);
                return NULL;
            }
            if (!optional) {
                Py_DECREF(out);
                Py_RETURN_NONE;
            }
            PyTuple_SET_ITEM(out, i, Py_NewRef(Py_None));
            continue;
        }
        Py_ssize_t len;
        PyObject *val = field_value(x, (int)spec, id_limit, &len);
        if (val == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        if (val == Py_None || (dim >= 0 && dims[dim] >= 0 && dims[dim] != len)) {
            Py_DECREF(val);
            Py_DECREF(out);
            Py_RETURN_NONE;
        }
        if (dim >= 0) {
            dims[dim] = len;
        }
        PyTuple_SET_ITEM(out, i, val);
    }
    return out;
}

/* A list of the numbers of a 1-D or 2-D float64 ("d"), int64 ("l"/"q") or bool ("?")
 * buffer, nested as ndarray.tolist() nests them; kind: 1 float, 0 int, 2 bool. NULL with
 * no error set where the buffer is not one of these or a float is not finite. */
static PyObject *list_of_buffer(Py_buffer *v, int kind) {
    const char *f = v->format ? v->format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') {
        f++;
    }
    const int is_float = strcmp(f, "d") == 0;
    const int is_int = (strcmp(f, "l") == 0 || strcmp(f, "q") == 0) && v->itemsize == 8;
    const int is_bool = strcmp(f, "?") == 0 && v->itemsize == 1;
    if ((kind == 1 && !is_float) || (kind == 0 && !is_int) || (kind == 2 && !is_bool) ||
        v->ndim < 1 || v->ndim > 2) {
        return NULL;
    }
    const Py_ssize_t rows = v->shape[0], cols = v->ndim == 2 ? v->shape[1] : 1;
    PyObject *out = PyList_New(rows);
    if (out == NULL) {
        return NULL;
    }
    for (Py_ssize_t i = 0; i < rows; i++) {
        PyObject *row = v->ndim == 2 ? PyList_New(cols) : NULL;
        if (v->ndim == 2 && row == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        for (Py_ssize_t j = 0; j < cols; j++) {
            const char *at = (const char *)v->buf + i * v->strides[0] +
                             (v->ndim == 2 ? j * v->strides[1] : 0);
            PyObject *x;
            if (is_float) {
                const double d = *(const double *)at;
                x = isfinite(d) ? PyFloat_FromDouble(d) : NULL;
            } else if (is_int) {
                x = PyLong_FromLongLong(*(const int64_t *)at);
            } else {
                x = PyBool_FromLong(*at != 0);
            }
            if (x == NULL) {
                Py_XDECREF(row);
                Py_DECREF(out);
                return NULL;
            }
            if (row != NULL) {
                PyList_SET_ITEM(row, j, x);
            } else {
                PyList_SET_ITEM(out, i, x);
            }
        }
        if (row != NULL) {
            PyList_SET_ITEM(out, i, row);
        }
    }
    return out;
}

/* A copy of a list of exact floats (kind 1) or exact ints (kind 0), finite; NULL with no
 * error set where it is not one. */
static PyObject *list_of_list(PyObject *x, int kind) {
    const Py_ssize_t n = PyList_GET_SIZE(x);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *e = PyList_GET_ITEM(x, i);
        if (kind == 1 ? !(PyFloat_CheckExact(e) && isfinite(PyFloat_AS_DOUBLE(e)))
                      : !PyLong_CheckExact(e)) {
            return NULL;
        }
    }
    if (kind == 0 && n > 0) {
        for (Py_ssize_t i = 0; i < n; i++) {
            int overflow = 0;
            (void)PyLong_AsLongLongAndOverflow(PyList_GET_ITEM(x, i), &overflow);
            if (overflow) {
                return NULL;
            }
        }
    }
    return PyList_GetSlice(x, 0, n);
}

/* to_map(msg, kind, plan, version) -> dict or None
 *
 * fdi.wire.codec._to_map of msg for the plan of its kind, (attribute, wire key, spec
 * code, optional) per field: the same map, where every value is plainly one the Python
 * encoder writes the same way (exact ints, floats, float64 / int64 / bool arrays, lists
 * of exact floats or ints, dict info); None otherwise, and the Python encoder decides.
 */
static PyObject *to_map(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "to_map takes 4 arguments");
        return NULL;
    }
    PyObject *msg = args[0], *kind = args[1], *plan = args[2], *version = args[3];
    if (!PyTuple_CheckExact(plan)) {
        PyErr_SetString(PyExc_TypeError, "plan: need a tuple");
        return NULL;
    }
    PyObject *out = PyDict_New();
    if (out == NULL || PyDict_SetItemString(out, "v", version) < 0 ||
        PyDict_SetItemString(out, "type", kind) < 0) {
        Py_XDECREF(out);
        return NULL;
    }
    const Py_ssize_t F = PyTuple_GET_SIZE(plan);
    for (Py_ssize_t i = 0; i < F; i++) {
        PyObject *f = PyTuple_GET_ITEM(plan, i);
        if (!PyTuple_CheckExact(f) || PyTuple_GET_SIZE(f) != 4) {
            Py_DECREF(out);
            PyErr_SetString(PyExc_TypeError, "plan: need (attribute, key, spec, optional)");
            return NULL;
        }
        const long spec = PyLong_AsLong(PyTuple_GET_ITEM(f, 2));
        const int optional = PyObject_IsTrue(PyTuple_GET_ITEM(f, 3));
        PyObject *x = PyObject_GetAttr(msg, PyTuple_GET_ITEM(f, 0));
        if (x == NULL || PyErr_Occurred() || optional < 0) {
            Py_XDECREF(x);
            Py_DECREF(out);
            return NULL;
        }
        PyObject *val = NULL;
        if (x == Py_None && optional) {
            Py_DECREF(x);
            continue;
        }
        if (spec == S_COUNT || spec == S_ID || spec == S_TICK_REF) {
            val = PyLong_CheckExact(x) ? Py_NewRef(x) : NULL;
        } else if (spec == S_FLOAT) {
            if (PyFloat_Check(x) && isfinite(PyFloat_AS_DOUBLE(x))) {
                val = PyFloat_FromDouble(PyFloat_AS_DOUBLE(x));
            }
        } else if (spec == S_INFO) {
            val = PyDict_CheckExact(x) ? PyDict_Copy(x) : NULL;
        } else if (spec == S_VEC2 || spec == S_MAT2 || spec == S_FLOATS || spec == S_IDS ||
                   spec == S_COUNTS || spec == S_BOOLS) {
            const int k = (spec == S_IDS || spec == S_COUNTS) ? 0 : spec == S_BOOLS ? 2 : 1;
            /* The encoder writes [] for any empty array, whatever its dtype. */
            if (PyList_CheckExact(x)) {
                val = PyList_GET_SIZE(x) == 0 ? PyList_New(0)
                      : k == 2                ? NULL
                                              : list_of_list(x, k);
            } else if (PyObject_CheckBuffer(x)) {
                Py_buffer v;
                if (PyObject_GetBuffer(x, &v, PyBUF_RECORDS_RO) == 0) {
                    if (v.len == 0) {
                        val = v.ndim >= 1 && v.shape[0] == 0 ? PyList_New(0) : NULL;
                    } else {
                        val = list_of_buffer(&v, k);
                    }
                    PyBuffer_Release(&v);
                } else {
                    PyErr_Clear();
                }
            }
        }
        Py_DECREF(x);
        if (val == NULL) {
            Py_DECREF(out);
            if (PyErr_Occurred()) {
                return NULL;
            }
            Py_RETURN_NONE;
        }
        const int bad = PyDict_SetItem(out, PyTuple_GET_ITEM(f, 1), val) < 0;
        Py_DECREF(val);
        if (bad) {
            Py_DECREF(out);
            return NULL;
        }
    }
    return out;
}

static PyMethodDef methods[] = {
    {"tx_batch", (PyCFunction)(void (*)(void))tx_batch, METH_FASTCALL,
     "tx_batch(objs, id_limit, version, max_hops): the columns of valid tx maps, or None."},
    {"from_map", (PyCFunction)(void (*)(void))from_map, METH_FASTCALL,
     "from_map(obj, kind, fields, id_limit, version): the fields of a valid map, or None."},
    {"to_map", (PyCFunction)(void (*)(void))to_map, METH_FASTCALL,
     "to_map(msg, kind, plan, version): the map the encoder writes for msg, or None."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "fdi.wire._fast",
    "Fast paths of fdi.wire's decoder for valid payloads; the Python decoder is the "
    "reference.",
    -1, methods,
};

PyMODINIT_FUNC PyInit__fast(void) { return PyModule_Create(&module); }
